# Uniform random, but with probability succeed_prob a uniformly random state-changing action
# (the env's successful_action_mask). A cheap CPU stand-in for DQN experience on the pucks world.
name: mixed
steps: ${env.collect_steps.${scale.name}}
last_n: 20000
succeed_prob: 0.5

# Uniform random policy over all actions (the paper's choice for simple environments).
name: random
steps: ${env.collect_steps.${scale.name}}
last_n: 20000

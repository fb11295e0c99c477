# @package _global_
# Seconds per job, for CI: tiny budgets everywhere; numbers mean nothing.
scale:
  name: smoke
  pucks_cells: 2
plan:
  episodes: 5
classifier:
  # Per OPI iteration; an env may ask for more (env.drn_steps).
  drn: {steps: "${oc.select:env.drn_steps.smoke,30}", filters: 16, eval_every: 10, batch_size: 32}
collect:
  last_n: 20000
  # One update every 4 steps: CPU seconds, not learning, are what smoke needs.
  dqn:
    exploration_steps: 150
    buffer_size: 1000
    second_stride: 1
    learning_starts: 60
    train_freq: 4
    # Uniform pixels almost never stack 3 pucks in a smoke budget (500 steps), and OPI needs a
    # rewarded transition.
    explore_succeed_prob: 1.0
    eval_episodes: 5
    # The slim network of scale=small.
    conv_layers: [[16, 8, 4], [32, 3, 1], [32, 3, 1], [32, 1, 1], [2, 1, 1]]
transfer:
  steps: 300
  # Shorter than the paper's 10 000: smoke reproduces nothing.
  exploration_steps: 100

# @package _global_
# CPU, minutes per job, meaningful numbers (SPEC 8): pucks images of 56x56, a 16-filter DRN
# with a short schedule, the DQN with the finer output map (second conv stride 1) so every
# puck pixel can be a greedy action, and budgets of 10 000 steps (epsilon over 2 500).
scale:
  name: small
  pucks_cells: 2
plan:
  episodes: 50
classifier:
  drn: {steps: 300, width: 16, eval_every: 50, batch_size: 64}
collect:
  dqn: {exploration_steps: 2500, buffer_size: 10000, second_stride: 1}
transfer:
  steps: 10000

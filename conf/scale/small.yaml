# @package _global_
# CPU, minutes per job, meaningful numbers (SPEC 8): pucks images of 56x56, a 16-filter DRN
# with a short schedule, the DQN with the finer output map (second conv stride 1) so every
# puck pixel can be a greedy action, and budgets of 10 000 steps (epsilon over 2 500).
# A DQN update costs ~0.25 s on one CPU thread at 56x56 or 112x112 (make bench), so 10 000
# steps take ~45 min; `collect.dqn.train_freq=4` updates 4x less often where that matters more.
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

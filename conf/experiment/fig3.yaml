# @package _global_
# Figure 3 (Section 5.2): online abstraction in blocks world, one run. The agent acts at random
# until the first rebuild, then plans in the quotient MDP rebuilt from all its experience every
# 3 000 steps; 15 000 steps per run, decision tree, no block-size threshold, at most 100 blocks.
#   python run.py env=blocks_world +experiment=fig3            # run 0: task 0 (goal 0, height 0)
#   python run.py env=blocks_world +experiment=fig3 seed=5     # run 5: task 5 (goal 1, height 1)
# `make reproduce-fig3` runs 100 of these (multirun_templates/sweep/fig3_<scale>.yaml) and
# `python -m opi_runner.reports.fig3` aggregates them from MLflow. Wolfe's setting (failures 0.2): fig3_wolfe.yaml.
defaults:
  - override /classifier: decision_tree

stages: [online]
# Run i solves task i mod 12, as the reference code: goal position i mod 4, height (i // 4) mod 3.
env:
  goal_position: ${mod:${seed},4}
  goal_height: ${mod:${floordiv:${seed},4},3}
thresholds:
  ta: 0
  tc: 0.0
  max_blocks: 100
classifier:
  projection_batch_size: 4096
plan:
  gamma: 0.99
online:
  total_steps: 15000
  rebuild_every: 3000
  bin_steps: 500

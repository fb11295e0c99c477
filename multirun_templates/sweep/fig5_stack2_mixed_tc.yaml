# @package _global_
# Figure 5's right panel on 2-puck stacking at small scale (results/fig5-small-stack2/fig5.png): T_c swept at
# T_a = 100 (see fig5_stack2_mixed_ta). y = plan/mean_episode_reward.
#   python run.py -m +sweep=fig5_stack2_mixed_tc tracking.experiment=fig5-small-stack2
#   python -m opi_runner.reports.fig5 --scale small --experiment fig5-small-stack2
defaults:
  - override /env: pucks_stack2
  - override /collect: mixed
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: small

stages: [collect, partition, plan]
pictures: false
hydra:
  sweeper:
    params:
      thresholds.ta: 100
      thresholds.tc: 0.5,0.9,0.99
      seed: range(3)

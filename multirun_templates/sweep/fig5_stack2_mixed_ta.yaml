# @package _global_
# Figure 5's left panel on 2-puck stacking at small scale (results/fig5-small-stack2/fig5.png): T_a swept at
# T_c = 0.9, mixed experience, 3 seeds (one dataset per seed, cached for every cell; DRN fits
# shared between cells). With fig5_stack2_mixed_tc (the right panel) it is that figure; the cell
# (100, 0.9) is in both. y = plan/mean_episode_reward.
#   python run.py -m +sweep=fig5_stack2_mixed_ta tracking.experiment=fig5-small-stack2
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
      thresholds.ta: 0,50,100,200
      thresholds.tc: 0.9
      seed: range(3)

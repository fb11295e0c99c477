# @package _global_
# Figure 5 at small scale, left panel: T_a swept at T_c = 0.9 on 2-puck stacking, mixed experience,
# 3 seeds (one dataset per seed, cached for every cell; DRN fits shared between cells). With
# fig5_small_tc (the right panel) it is the CPU-sized figure; the cell (100, 0.9) is in both.
# y = plan/mean_episode_reward; `python -m opi_runner.reports.fig5 --scale small` draws it.
#   python run.py -m +sweep=fig5_small_ta tracking.experiment=fig5-small    (make reproduce-fig5 SCALE=small)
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

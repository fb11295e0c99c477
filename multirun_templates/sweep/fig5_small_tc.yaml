# @package _global_
# Figure 5 at small scale, right panel: T_c swept at T_a = 100 (see fig5_small_ta).
# y = plan/mean_episode_reward; `python -m opi_runner.reports.fig5 --scale small` draws it.
#   python run.py -m +sweep=fig5_small_tc tracking.experiment=fig5-small    (make reproduce-fig5 SCALE=small)
defaults:
  - override /env: pucks_stack3
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: small

stages: [collect, partition, plan]
pictures: false
hydra:
  sweeper:
    params:
      env: pucks_stack3,pucks_component3,pucks_stairs3
      thresholds.ta: 100
      thresholds.tc: 0.5,0.9,0.99
      seed: range(3)

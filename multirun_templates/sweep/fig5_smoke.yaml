# @package _global_
# Figure 5 for CI: 2-puck stacking, T_a in {0, 100} at T_c = 0.9, one seed.
# y = plan/mean_episode_reward; `python -m opi_runner.reports.fig5 --scale smoke` draws it.
#   python run.py -m +sweep=fig5_smoke tracking.experiment=fig5-smoke    (make reproduce-fig5 SCALE=smoke)
defaults:
  - override /env: pucks_stack2
  - override /collect: mixed
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: smoke

stages: [collect, partition, plan]
pictures: false
hydra:
  sweeper:
    params:
      thresholds.ta: 0,100
      thresholds.tc: 0.9
      seed: range(1)

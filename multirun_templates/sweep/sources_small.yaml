# @package _global_
# OPI's sources at small scale: the three 3-puck tasks of Figure 5 and Table 1, and 2-puck
# stacking, 5 seeds each, with the default settings (collect -> partition -> plan). With
# sources_small_minimal (the same datasets' planning ceilings) it is results/sources-small/.
#   python run.py -m +sweep=sources_small tracking.experiment=sources-small    (make reproduce-sources SCALE=small)
# `python -m opi_runner.reports.sources --scale small` writes results/sources-small/sources.*.
defaults:
  - override /env: pucks_stack3
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: small

stages: [collect, partition, plan]
hydra:
  sweeper:
    params:
      env: pucks_stack3,pucks_component3,pucks_stairs3,pucks_stack2
      seed: range(5)

# @package _global_
# The sources study in seconds (CI): one seed of 3-puck stacking, OPI and its ceiling; numbers mean nothing.
#   python run.py -m +sweep=sources_smoke tracking.experiment=sources-smoke    (make reproduce-sources SCALE=smoke)
defaults:
  - override /env: pucks_stack3
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: smoke

stages: [collect, partition, plan]
pictures: false
hydra:
  sweeper:
    params:
      partition_from: opi,minimal
      seed: 0

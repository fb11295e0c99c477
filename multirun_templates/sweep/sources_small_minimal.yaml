# @package _global_
# The planning ceiling of the sources_small datasets: the DRN fitted on the minimal
# homomorphism's labels instead of OPI (partition_from=minimal), seed 0 of each task.
# docs/abstraction.md says what it bounds. Part of make reproduce-sources.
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
      seed: 0
      # a sweeper param, not a fixed key: its jobs are points of their own (reports.plan)
      partition_from: minimal

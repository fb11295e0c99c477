# @package _global_
# The DQN in float32 and in mixed precision (collect.dqn.precision=bfloat16), same seeds: the
# collection's greedy success, rewarded transitions and training curve side by side.
#   python run.py -m +sweep=precision_small tracking.experiment=precision-small  (make reproduce-precision)
# `python -m opi_runner.reports.precision --scale small` writes results/precision-small/precision.*.
defaults:
  - override /collect: dqn
  - override /scale: small

stages: [collect]
pictures: false
hydra:
  sweeper:
    params:
      env: pucks_stack2,pucks_stack3
      seed: range(5)
      collect.dqn.precision: float32,bfloat16

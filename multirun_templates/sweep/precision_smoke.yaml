# @package _global_
# The DQN in float32 and in mixed precision (collect.dqn.precision=bfloat16), same seeds: the
# collection's greedy success, rewarded transitions and training curve side by side.
#   python run.py -m +sweep=precision_smoke tracking.experiment=precision-smoke  (make reproduce-precision)
# `python -m opi_runner.reports.precision --scale smoke` writes results/precision-smoke/precision.*.
defaults:
  - override /collect: dqn
  - override /scale: smoke

stages: [collect]
pictures: false
hydra:
  sweeper:
    params:
      env: pucks_stack2
      seed: 0
      collect.dqn.precision: float32,bfloat16

# @package _global_
# Figure 5 grid on 2-puck stacking, sized for a CPU at scale=small (5 seeds).
#   python run.py -m +sweep=fig5_stack2 scale=small hydra/launcher=joblib
defaults:
  - override /env: pucks_stack2
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks

pictures: false
hydra:
  sweeper:
    params:
      thresholds.ta: 0,50,100
      thresholds.tc: 0.5,0.9,0.99
      seed: range(5)

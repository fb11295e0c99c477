# @package _global_
# A 2x2 threshold grid on blocks world: the quickest sweep (seconds per job on a laptop).
#   python run.py -m +sweep=thresholds_blocks_world hydra/launcher=joblib
defaults:
  - override /env: blocks_world

hydra:
  sweeper:
    params:
      thresholds.ta: 0,5
      thresholds.tc: 0.0,0.9

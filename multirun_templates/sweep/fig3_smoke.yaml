# @package _global_
# Figure 3 for CI: 4 runs of 3 000 steps, a rebuild every 1 000, the curve in bins of 250.
#   python run.py -m +experiment=fig3 +sweep=fig3_smoke tracking.experiment=fig3-smoke
pictures: false
online:
  total_steps: 3000
  rebuild_every: 1000
  bin_steps: 250
hydra:
  sweeper:
    params:
      seed: range(4)

# @package _global_
# Figure 3 at paper scale: 100 runs (run i = seed i solves task i mod 12) of 15 000 steps, a
# rebuild every 3 000 steps, the curve in bins of 500 steps. With +experiment=fig3:
#   python run.py -m +experiment=fig3 +sweep=fig3_paper tracking.experiment=fig3-paper
pictures: false
online:
  total_steps: 15000
  rebuild_every: 3000
  bin_steps: 500
hydra:
  sweeper:
    params:
      seed: range(100)

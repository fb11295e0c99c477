# @package _global_
# Figure 3 on Wolfe's setting at paper scale: 100 runs (run i = seed i solves task i mod 12) of
# 15 000 steps with the split test, and the same 100 with the paper's rule. With
# +experiment=fig3_wolfe (`make reproduce-fig3 SCALE=paper FIG3=wolfe`):
#   python run.py -m +experiment=fig3_wolfe +sweep=fig3_wolfe_paper tracking.experiment=fig3_wolfe-paper
pictures: false
online:
  total_steps: 15000
  rebuild_every: 3000
  bin_steps: 500
hydra:
  sweeper:
    params:
      thresholds.split: test,exact
      seed: range(100)

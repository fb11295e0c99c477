# @package _global_
# Figure 3 on Wolfe's setting at small scale: the paper's protocol with 24 runs per split rule
# (two runs of each of the 12 tasks). With +experiment=fig3_wolfe:
#   python run.py -m +experiment=fig3_wolfe +sweep=fig3_wolfe_small tracking.experiment=fig3_wolfe-small
pictures: false
online:
  total_steps: 15000
  rebuild_every: 3000
  bin_steps: 500
hydra:
  sweeper:
    params:
      thresholds.split: test,exact
      seed: range(24)

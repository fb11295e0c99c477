# @package _global_
# Figure 3 on Wolfe's setting for CI: 2 runs per split rule of 3 000 steps, a rebuild every 1 000.
#   python run.py -m +experiment=fig3_wolfe +sweep=fig3_wolfe_smoke tracking.experiment=fig3_wolfe-smoke
pictures: false
online:
  total_steps: 3000
  rebuild_every: 1000
  bin_steps: 250
hydra:
  sweeper:
    params:
      thresholds.split: test,exact
      seed: range(2)

# @package _global_
# Figure 5 at small scale, left panel: T_a swept at T_c = 0.9 on the paper's three tasks (stack 3,
# component 3, stairs 3), DQN experience (scale=small: 10 000 steps, guided exploration), 3 seeds.
# The datasets are Table 1's sources (same collect config and seeds: one cache entry each when
# both run from one snapshot), and the cell (100, 0.9) is Table 1's partition. With fig5_small_tc
# (the right panel) it is the CPU-sized figure. y = plan/mean_episode_reward;
# `python -m opi_runner.reports.fig5 --scale small` draws it. T_a reaches 400 (4% of the 10 000
# transitions): at 100 the 16-filter DRN's errors split 3-puck stacking to the 10-block cap.
#   python run.py -m +sweep=fig5_small_ta tracking.experiment=fig5-small    (make reproduce-fig5 SCALE=small)
defaults:
  - override /env: pucks_stack3
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: small

stages: [collect, partition, plan]
pictures: false
hydra:
  sweeper:
    params:
      env: pucks_stack3,pucks_component3,pucks_stairs3
      thresholds.ta: 0,100,200,400
      thresholds.tc: 0.9
      seed: range(3)

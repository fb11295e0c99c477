# @package _global_
# Figure 5 at paper scale (a GPU job): T_a x T_c on the three tasks, DQN experience, 20 seeds.
# The paper does not list its grid values; these span "no guard" to "strict guard".
# One task: add env=pucks_stack3 (a command-line value replaces the template's).
# y = plan/mean_episode_reward; `python -m opi_runner.reports.fig5 --scale paper` draws it.
#   python run.py -m +sweep=fig5_paper tracking.experiment=fig5-paper    (make reproduce-fig5 SCALE=paper)
defaults:
  - override /env: pucks_stack3
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: paper

stages: [collect, partition, plan]
pictures: false
hydra:
  sweeper:
    params:
      env: pucks_stack3,pucks_component3,pucks_stairs3
      thresholds.ta: 0,25,50,100,200
      thresholds.tc: 0.5,0.9,0.95,0.99,0.999
      seed: range(20)

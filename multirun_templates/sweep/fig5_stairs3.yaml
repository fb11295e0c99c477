# @package _global_
# Figure 5 grid for pucks_stairs3: T_a x T_c, 20 seeds (the paper's protocol); y = plan/mean_episode_reward.
#   python run.py -m +sweep=fig5_stairs3 scale=small hydra/launcher=joblib
# The paper does not list its grid values; these span "no guard" to "strict guard".
defaults:
  - override /env: pucks_stairs3
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks

pictures: false
hydra:
  sweeper:
    params:
      thresholds.ta: 0,25,50,100,200
      thresholds.tc: 0.5,0.9,0.95,0.99,0.999
      seed: range(20)

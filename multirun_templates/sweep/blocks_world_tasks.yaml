# @package _global_
# All 12 blocks-world tasks (goal position x goal height) with the decision tree, 10 seeds.
#   python run.py -m +sweep=blocks_world_tasks hydra/launcher=joblib
defaults:
  - override /env: blocks_world
  - override /classifier: decision_tree

pictures: false
hydra:
  sweeper:
    params:
      env.goal_position: 0,1,2,3
      env.goal_height: 0,1,2
      seed: range(10)

# Blocks world (SPEC 1.3): 3 blocks, 4 positions, 12 tasks = goal_position x goal_height.
name: blocks_world
id: opi/BlocksWorld-v0
goal_position: 0
goal_height: 0
kwargs:
  goal_position: ${env.goal_position}
  goal_height: ${env.goal_height}
  num_blocks: 3
  num_positions: 4
  num_distractor_colors: 0
  failure_probability: 0.0
# 15 000 random steps (the paper's per-task budget) visit every state-action pair; at 3 000 the
# tree mislabels untried pairs and OPI over-splits (tests/core/test_acceptance_tabular.py).
collect_steps: {smoke: 2000, small: 15000, paper: 15000}
# The paper caps blocks world at 100 state-action blocks.
max_blocks: 100

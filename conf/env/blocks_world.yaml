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
collect_steps: {smoke: 500, small: 3000, paper: 3000}
# The paper caps blocks world at 100 state-action blocks.
max_blocks: 100

# Continuous pucks world (SPEC 1.1), task "stack" with 2 pucks. Image = scale.pucks_cells * 28 px.
name: pucks_stack2
id: opi/PucksStack2-v0
kwargs:
  task: stack
  num_pucks: 2
  num_cells: ${scale.pucks_cells}
  cell_size: 28
  height_noise: 0.0
collect_steps: {smoke: 200, small: 5000, paper: 40000}
# The paper's block cap for the pucks world.
max_blocks: 10

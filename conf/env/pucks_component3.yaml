# Continuous pucks world (SPEC 1.1), task "component" with 3 pucks. Image = scale.pucks_cells * 28 px.
name: pucks_component3
id: opi/PucksComponent3-v0
kwargs:
  task: component
  num_pucks: 3
  num_cells: ${scale.pucks_cells}
  cell_size: 28
  height_noise: 0.0
collect_steps: {smoke: 500, small: 10000, paper: 800000}
# The 16-filter DRN of scale=small fits 1000 steps per OPI iteration on 3-puck images: at 300 its
# validation accuracy falls to 0.88 by the second split; at 1000 it stays above 0.96 up to 6
# blocks (the best steps of 1500-step fits were 900-950). README, "Sources for the 3-puck tasks".
drn_steps: {small: 1000}
# The paper's block cap for the pucks world.
max_blocks: 10

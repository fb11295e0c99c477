# The 4x4 grid pucks world of the paper's Figure 1 (2 pucks: a 3-state quotient MDP).
name: grid_pucks
id: opi/GridPucks-v0
kwargs:
  num_cells: 4
  num_pucks: 2
collect_steps: {smoke: 500, small: 3000, paper: 3000}
max_blocks: 10

# The 4x4 grid pucks world of the paper's Figure 1 (2 pucks: a 3-state quotient MDP).
name: grid_pucks
id: opi/GridPucks-v0
kwargs:
  num_cells: 4
  num_pucks: 2
# Random experience needs ~20 000 steps to find the Figure 1 quotient reliably (5/5 seeds).
collect_steps: {smoke: 2000, small: 20000, paper: 20000}
max_blocks: 10

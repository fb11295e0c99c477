# FrozenLake-v1 (Gymnasium toy text) with its keyword arguments as plain keys, e.g.
#   python run.py env=frozen_lake env.kwargs.map_name=8x8 env.kwargs.is_slippery=true \
#       thresholds.split=test collect.steps=100000 collect.last_n=100000
# (`env=gym` takes any Gymnasium id; there FrozenLake's map needs `++env.kwargs.map_name=8x8`).
name: frozen_lake
id: FrozenLake-v1
kwargs:
  map_name: 4x4
  is_slippery: false
collect_steps: {smoke: 500, small: 3000, paper: 3000}
# Slippery 8x8 has ~190 minimal blocks (results/frozen-lake-budget/frozen_lake_budget_8x8.md).
max_blocks: 400

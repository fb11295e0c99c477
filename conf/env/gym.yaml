# Any registered Gymnasium id with a Discrete action space, e.g.
#   python run.py env=gym env.id=CliffWalking-v1 'env.kwargs={}'
name: gym
id: FrozenLake-v1
kwargs:
  is_slippery: false
collect_steps: {smoke: 500, small: 3000, paper: 3000}
max_blocks: 100

# @package _global_
# One Table 1 row: the three methods x 10 trials on the pair given on the command line, e.g.
#   python run.py -m +sweep=table1_methods env=pucks_stack2 transfer=stack2_to_stack3 scale=paper
# The source stages (DQN collection, OPI, quotient MDP) are cached once per seed and shared by
# the three methods.
defaults:
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks

pictures: false
# Table 1 needs only the metric: a trial ends once it is reached.
transfer:
  stop_at_target: true
hydra:
  sweeper:
    params:
      transfer.method: options,baseline,share_weights
      seed: range(10)

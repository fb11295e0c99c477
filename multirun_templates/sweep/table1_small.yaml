# @package _global_
# Table 1 at scale=small: CPU: 5 trials at 56x56, resumable.
# 10 pairs x 3 methods x 5 trial(s) (trial = seed); the transfer budget is conf/scale/small.yaml's
# transfer.steps. The source stages (DQN collection, OPI, quotient MDP) are cached once per source
# task and seed and shared by every pair and method using them.
#   python run.py -m +sweep=table1_small tracking.experiment=table1-small    (make reproduce-table1 SCALE=small)
defaults:
  - override /collect: dqn
  - override /classifier: drn
  - override /thresholds: pucks
  - override /scale: small

pictures: false
# Table 1 needs only the metric: a trial ends once it is reached.
transfer:
  stop_at_target: true
hydra:
  sweeper:
    params:
      +table1_pair: stack2_to_stack3,stack3_to_two_stacks,stack2_to_stairs3,stack3_to_stairs3,stack2_to_component3,stairs3_to_stack3,stairs3_to_two_stacks,stairs3_to_component3,component3_to_stack3,component3_to_stairs3
      transfer.method: options,baseline,share_weights
      seed: range(5)

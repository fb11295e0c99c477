# Table 1 pair (SPEC 6): source task pucks_stack2 -> target task pucks_stack3.
# Run it with the source as the job's env:  env=pucks_stack2 transfer=stack2_to_stack3
# method: options (the paper's), baseline (DQN from scratch), share_weights (DQN from the source's weights).
defaults:
  - /env@target_env: pucks_stack3
  - _self_

name: stack2_to_stack3
method: options
source: pucks_stack2
target: pucks_stack3

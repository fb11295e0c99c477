# @package _global_
# Table 1 pair stack2_to_stack3: the job runs on the source task (pucks_stack2) and transfers to the target.
defaults:
  - override /env: pucks_stack2
  - override /transfer: stack2_to_stack3

# @package _global_
# Table 1 pair stack3_to_two_stacks: the job runs on the source task (pucks_stack3) and transfers to the target.
defaults:
  - override /env: pucks_stack3
  - override /transfer: stack3_to_two_stacks

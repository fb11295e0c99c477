# @package _global_
# Table 1 pair stairs3_to_two_stacks: the job runs on the source task (pucks_stairs3) and transfers to the target.
defaults:
  - override /env: pucks_stairs3
  - override /transfer: stairs3_to_two_stacks

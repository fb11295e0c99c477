# @package _global_
# Table 1 pair component3_to_stairs3: the job runs on the source task (pucks_component3) and transfers to the target.
defaults:
  - override /env: pucks_component3
  - override /transfer: component3_to_stairs3

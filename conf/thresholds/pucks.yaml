# Thresholds that guard the DRN's projection on the pucks world. T_c 0.9 / T_a 100 passed
# scripts/pucks_stack2_drn.py on seeds 0-2; T_c 0.95 / T_a 50 failed seed 1 (phantom blocks up
# to the cap: some holding states had no "place on the puck" pixel above 0.95).
ta: 100
tc: 0.9
max_blocks: ${env.max_blocks}
max_iterations: 20
# Only next states whose key is certain count toward T_a: the DRN's small action regions peak
# below T_c now and then, and such keys pass T_a as phantom splits (docs/abstraction.md).
ta_counts: certain
certain_below: 0.5
# split: "exact" is the paper's split (deterministic dynamics); "test" splits a block only where a
# G-test at level alpha says its pairs' (reward, next block) distributions differ (stochastic dynamics).
split: exact
alpha: 1.0e-6
# States per classifier call in State Projection: the classifier's choice.
projection_batch_size: ${classifier.projection_batch_size}

# OPI thresholds (paper Section 3.3). ta: block size threshold T_a; tc: confidence threshold
# T_c; max_blocks: the block cap (10 for pucks, 100 for blocks world: taken from the env).
ta: 0
tc: 0.0
max_blocks: ${env.max_blocks}
max_iterations: 50
# "all" counts every transition against T_a (the paper's words); "confident" counts only
# transitions whose next state is predicted with confidence >= T_c (the reference code); "certain"
# only those whose next state's key has no block in doubt (see certain_below).
ta_counts: all
# With ta_counts=certain: a block whose best action in a state has a lower probability is clearly
# absent from its key (at or above tc it is clearly present; between the two the state is uncertain
# and its transitions do not count toward ta).
certain_below: 0.5
# split: "exact" is the paper's split (deterministic dynamics); "test" splits a block only where a
# G-test at level alpha says its pairs' (reward, next block) distributions differ (stochastic dynamics).
split: exact
alpha: 1.0e-6
# States per classifier call in State Projection: the classifier's choice.
projection_batch_size: ${classifier.projection_batch_size}

# Thresholds that guard the DRN's projection on the pucks world (SPEC 8 findings).
ta: 50
tc: 0.95
max_blocks: ${env.max_blocks}
max_iterations: 20
ta_counts: all

# @package _global_
# Figure 3 on Wolfe & Barto's blocks world (beyond the paper): the protocol of `fig3` (online
# abstraction, 15 000 steps, a rebuild every 3 000, decision tree, cap 100) with moves that
# fail with probability 0.2 (a failed move is a no-op costing -1), OPI with the split test and
# a quotient MDP of estimated probabilities. `thresholds.split=exact` is the paper's rule on
# the same env (the contrast of `make reproduce-fig3 FIG3=wolfe`).
#   python run.py +experiment=fig3_wolfe seed=5                          # task 5, split test
#   python run.py +experiment=fig3_wolfe seed=5 thresholds.split=exact   # the paper's rule
defaults:
  - fig3

env:
  kwargs:
    failure_probability: 0.2
thresholds:
  split: test

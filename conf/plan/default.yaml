# Planning in the quotient MDP (SPEC 4): value iteration, then 50 evaluation episodes.
episodes: 50
gamma: 0.99
# "state_block": the quotient's transitions per abstract state and block, estimated from counts
# (beyond the paper; on a homomorphism it plans as the paper's); "block": Definition 6, each
# block leads to its transitions' majority key.
quotient: state_block

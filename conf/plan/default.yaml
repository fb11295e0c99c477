# Planning in the quotient MDP (SPEC 4): value iteration, then 50 evaluation episodes.
episodes: 50
gamma: 0.99

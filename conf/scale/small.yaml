# @package _global_
# CPU, minutes per job, meaningful numbers (SPEC 8): pucks images of 56x56, a 16-filter DRN
# with a short schedule, and a slimmer DQN. The paper's DQN costs ~0.25 s per update on one
# CPU thread at 112x112, and so does its finer 56x56 variant (make bench); the slim network
# below keeps the finer variant's output stride of 4 (14x14 Q-maps, every puck has a greedy
# pixel: tests/pipeline/test_config.py) with fewer and smaller filters, ~6x cheaper (~40 ms).
# It learns 2-puck stacking to 100% in ~2 000 steps. Transfer (Table 1): the paper's epsilon
# schedule (10 000 steps, SPEC 5) and a 20 000-step budget, which with stop_at_target lets the
# late trials finish (the paper's baselines need 3 400-10 200 steps).
# Sources: 10 000 DQN steps with uniform exploration never build a 3-puck goal (0 rewarded
# transitions in 500 episodes); the paper trains them for 800 000 steps. Here half of the
# collecting DQN's exploratory actions are random state-changing ones and half uniform pixels
# (guided exploration, collection only; greedy actions are the DQN's own): the state-changing
# half builds goals (3-puck stacking: ~450 goal transitions, ~0.5 greedy success in 10 000
# steps), the uniform half gives the DRN the "do nothing" pixels away from the pucks that it
# needs to ground actions (docs/abstraction.md; at 1.0 planning in the exact quotient fell to 3.4).
scale:
  name: small
  pucks_cells: 2
plan:
  episodes: 50
classifier:
  # Per OPI iteration; an env may ask for more (env.drn_steps).
  drn: {steps: "${oc.select:env.drn_steps.small,300}", filters: 16, eval_every: 50, batch_size: 64}
collect:
  dqn:
    exploration_steps: 2500
    buffer_size: 10000
    second_stride: 1
    conv_layers: [[16, 8, 4], [32, 3, 1], [32, 3, 1], [32, 1, 1], [2, 1, 1]]
    explore_succeed_prob: 0.5
transfer:
  steps: 20000
  exploration_steps: 10000

# @package _global_
# The paper's settings (a GPU job): 112x112 images, the DRN's 1500-step schedule, the DQN
# annealing epsilon over 40 000 steps, collection budgets per task from the env configs; the
# transfer DQN anneals over 0.025 x 400 000 = 10 000 steps of a 400 000-step budget (SPEC 5).
scale:
  name: paper
  pucks_cells: 4
plan:
  episodes: 50
classifier:
  # Per OPI iteration; an env may ask for more (env.drn_steps).
  drn: {steps: "${oc.select:env.drn_steps.paper,1500}", filters: 32, eval_every: 100, batch_size: 64}
collect:
  dqn: {exploration_steps: 40000, buffer_size: 10000, second_stride: 2}
transfer:
  steps: 400000
  exploration_steps: 10000

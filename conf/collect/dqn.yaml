# Fully convolutional DQN on stable-baselines3 (SPEC 2). The paper used Momentum lr 1e-4;
# SPEC 8 found Adam lr 1e-4 learns ~7x faster without prioritized replay, so adam is the
# default and `collect.dqn.optimizer=momentum` gives the paper's setting.
name: dqn
steps: ${env.collect_steps.${scale.name}}
last_n: 20000
dqn:
  # The collection budget (the transfer stage's DQN trains for transfer.steps instead).
  total_steps: ${collect.steps}
  optimizer: adam
  learning_rate: 1.0e-4
  momentum: 0.9
  buffer_size: 10000
  batch_size: 32
  gamma: 0.9
  learning_starts: 60
  target_update_interval: 100
  train_freq: 1
  gradient_steps: 1
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.1
  exploration_steps: 40000
  max_grad_norm: 10.0
  n_envs: 1
  second_stride: 2
  # null: the paper's layers (with second_stride); or [[filters, kernel, stride], ...].
  conv_layers: null
  # Collection only: probability that an exploratory action is a random state-changing action
  # instead of a uniform pixel (0: the paper's uniform exploration; the transfer DQNs always
  # explore uniformly).
  explore_succeed_prob: 0.0
  # Collection only: greedy episodes after training that measure the DQN's success rate
  # (collect/greedy_success_rate; share_weights transfer starts from this DQN). 0: none.
  eval_episodes: 100
  # float32 (the paper's), or bfloat16: mixed precision, faster on CPUs with AVX-512 BF16 or
  # AMX and on GPUs, not the same arithmetic: its greedy policies are worse on 3-puck stacking
  # (README, "The DQN in mixed precision"; check a task with make reproduce-precision).
  precision: float32

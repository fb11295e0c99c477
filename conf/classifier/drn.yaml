# Dilated residual network (SPEC 3): one forward pass scores every pixel action.
name: drn
projection_batch_size: 32
# Reuse a DRN fit of the same dataset, labels, seed and settings from the stage cache: the jobs
# of a T_a x T_c grid share their first iteration (the reward split) and often more.
cache_fits: true
drn:
  steps: 1500
  batch_size: 64
  learning_rate: 0.1
  weight_decay: 1.0e-4
  filters: 32
  momentum: 0.9
  val_fraction: 0.2
  eval_every: 100
  oversample: true
  calibrate: true
  train_eval_samples: 2000

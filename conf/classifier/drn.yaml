# Dilated residual network (SPEC 3): one forward pass scores every pixel action.
name: drn
projection_batch_size: 32
drn:
  steps: 1500
  batch_size: 64
  learning_rate: 0.1
  weight_decay: 1.0e-4
  width: 32
  eval_every: 100

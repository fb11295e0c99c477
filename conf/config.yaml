# The composed job: collect -> partition -> plan -> transfer (`stages=[...]` picks a subset).
# Every group mirrors a module of src/opi_runner (see docs/design.md).
defaults:
  - run_schema
  - env: blocks_world
  - collect: random
  - classifier: decision_tree
  - thresholds: default
  - plan: default
  - transfer: none
  - tracking: local
  - scale: small
  - _self_
  - override hydra/job_logging: default
  # Checks, skips and names every grid point before submission (opi_runner/pipeline/sweep.py).
  - override hydra/sweeper: opi

stages: [collect, partition, plan, transfer]
seed: 0
# auto: cuda when available, else cpu.
device: auto
# torch threads per job; keep 1 when jobs run in parallel (SPEC 8: 2 threads on shared cores
# made a DQN step ~50x slower).
threads: 1
cache_dir: ${project_root:}/.cache/stages
pictures: true

hydra:
  # Ready-made grids (`+sweep=NAME`) live in multirun_templates/sweep/.
  searchpath:
    - file://${oc.env:OPI_PROJECT_ROOT,.}/multirun_templates
  job:
    chdir: false
    env_set:
      # One BLAS thread per job: parallel sweeps on few cores.
      OMP_NUM_THREADS: "1"
      # Set per grid point by the sweeper (opi_runner/pipeline/sweep.py): run name and parent run.
      OPI_RUN_NAME: ""
      OPI_PARENT_RUN_ID: ""
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    mlflow_parent:
      _target_: opi_runner.pipeline.callbacks.MlflowSweepCallback

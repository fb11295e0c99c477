# @package hydra.launcher
# submitit on SLURM, one CPU per job (threads=1 in conf/config.yaml: raise both together).
# Add the cluster's own settings on the command line, e.g.
#   python run.py -m seed=0,1 hydra/launcher=slurm hydra.launcher.partition=NAME
# Needs SLURM job accounting (sacct): see README, "Running on a SLURM cluster".
# Job logs: <sweep dir>/.submitit/<SLURM job id>/ (stdout, stderr, the submitted and result pickles).
defaults:
  - submitit_slurm

# submitit's SLURM launcher that waits for every job (a cancelled one comes back FAILED).
_target_: hydra_plugins.opi_runner_slurm.SlurmLauncher
cpus_per_task: 1
mem_gb: 4
timeout_min: 60

# @package _global_
# Run a sweep's jobs on a SLURM cluster through Hydra's submitit launcher:
#   pip install -e '.[slurm]'
#   python -m pipeline --multirun experiment=optuna_sweep +cluster=slurm hydra.launcher.partition=cpu
# Each job is one SLURM task; the Optuna sweeper asks for hydra.sweeper.n_jobs trials at a time.
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 2
    mem_gb: 8
    nodes: 1
    tasks_per_node: 1
    array_parallelism: 64
  sweeper:
    n_jobs: 32

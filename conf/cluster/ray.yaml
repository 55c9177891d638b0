# @package _global_
# Run a sweep's jobs on a Ray cluster through Hydra's Ray launcher (connects to a running
# cluster with `ray start --head` / RAY_ADDRESS):
#   pip install -e '.[ray]'
#   python -m pipeline --multirun experiment=optuna_sweep +cluster=ray
defaults:
  - override /hydra/launcher: ray

hydra:
  launcher:
    ray:
      init:
        address: auto
      remote:
        num_cpus: 2
  sweeper:
    n_jobs: 32

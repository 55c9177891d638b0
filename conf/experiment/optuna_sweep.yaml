# @package _global_
# Optuna (TPE) sweep over the sheet parameters, minimising the multiscale mean paper ATE/m on
# a short simulated drive set; trials run in parallel with the joblib launcher (one per core;
# hydra.launcher.n_jobs=N to change).
#   make sweep                (= python -m pipeline --multirun experiment=optuna_sweep)
#   make sweep ARGS='hydra.sweeper.n_trials=40 data.n_drives=4'
# A failed job is recorded (Optuna marks the trial failed, its error a user attribute) and the
# sweep goes on; the summary table of every job is written to <sweep folder>/summary.csv
# afterwards. Running it again continues the stored study with new parameters
# (pipeline/sweeps/optuna_sweeper.py: a sampler seed per trial, stale trials marked failed).
# Integer ranges: int(interval(1, 3)) is 1, 2 or 3 under Optuna; range(1, 4) would be 1..4 here
# (Optuna's bounds are inclusive) but 1..3 under Hydra's basic sweeper.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe
  - override /hydra/launcher: joblib
  - override /logs: "off"
  - override /model: multiscale

experiment_name: optuna_sweep
progress: false
compute:
  n_jobs: 1  # the launcher already runs one job per core
objective: multi
data:
  n_drives: 2
  length_km: 4.0
report:
  figures: false
hydra:
  sweeper:
    _target_: hydra_plugins.mcan_sweeper.study_sweeper.StudySweeper
    direction: minimize
    study_name: mcan_sweep
    storage: ${sqlite_url:outputs/sweeps/optuna.db}  # any SQLAlchemy URL; null: in memory
    n_trials: 8
    n_jobs: 2
    max_failure_rate: 1.0
    sampler:
      seed: 123
    params:
      network.sheet.gamma: interval(0.05, 1.0)
      network.sheet.phi: tag(log, interval(1.0e-4, 5.0e-3))
      network.sheet.excitation_radius: int(interval(1, 3))

# MCAN pipeline: `python -m pipeline` (or `make run`) runs generate -> track -> score on the
# embedded offline default (simulated drives through central Helsinki). Override anything on
# the command line, e.g. `python -m pipeline data.n_drives=5 city=berlin stages=[generate]`.
defaults:
  - base_config
  - data: city
  - city: helsinki
  - model: both
  - network: tuned
  - ga: paper
  - compute: local
  - logs: full
  - tracking: local
  - _self_
  - experiment: null
  - override hydra/job_logging: rich
  - override hydra/hydra_logging: quiet_db

seed: 0
stages: [generate, track, score]
input: null
progress: true
objective: auto
experiment_name: default

hydra:
  run:
    # a new folder per run: ${unique_dir:} adds _1, _2, ... when the name is taken
    dir: ${unique_dir:outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${experiment_name}}
  sweep:
    dir: ${unique_dir:outputs/sweeps/${now:%Y-%m-%d_%H-%M-%S}_${experiment_name}}
    subdir: ${hydra.job.num}
  callbacks:
    # what is written to stderr while the config is composed is held until the run or sweep
    # starts (a bad override then ends as one line: pipeline/config/overrides.py)
    stderr:
      _target_: pipeline.run.StderrRelease
    # the run or sweep folder can be written (a read-only or full disk is one line, exit 2)
    outputs:
      _target_: pipeline.run.OutputsWritable
    # a sweep through the Ray launcher: its cluster answers before any job is launched
    launcher:
      _target_: pipeline.compute.LauncherReachable
    # every multirun is one MLflow parent run, each job a child run (tracking=off: none); listed
    # first so that it ends last (Hydra ends callbacks in reverse), after summary.csv is written
    tracking:
      _target_: pipeline.records.mlflow_store.SweepTracking
    # every multirun writes <sweep folder>/summary.csv (status and error of every job)
    summary:
      _target_: pipeline.sweeps.sweep.SweepSummary
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [seed, experiment]

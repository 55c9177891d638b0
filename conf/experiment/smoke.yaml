# @package _global_
# A tiny end-to-end run (small sheets, short drives, a 3-generation GA) for checks.
#   python -m pipeline experiment=smoke
defaults:
  - override /ga: small
  - override /logs: light

experiment_name: smoke
stages: [generate, tune, track, score]
data:
  n_drives: 1
  length_km: 1.0
model:
  trackers:
    single: {scales: [1.0], size: 48}
    multi: {scales: [0.25, 1.0, 4.0, 16.0], size: 32}
ga:
  population: 4
  generations: 2
  steps: 40
  ring_sheet_size: 16

# The paper's comparison: single-scale baseline and multiscale MCAN, 40,000 neurons each.
defaults:
  - base_model
  - _self_
trackers:
  single: {scales: [1.0], size: 200}
  multi: {scales: [0.25, 1.0, 4.0, 16.0], size: 100}

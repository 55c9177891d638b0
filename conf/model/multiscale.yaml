# MCAN only: four 100x100 sheets at 0.25, 1, 4 and 16 m per neuron.
defaults:
  - base_model
  - _self_
trackers:
  multi: {scales: [0.25, 1.0, 4.0, 16.0], size: 100}

# The single-scale baseline only: one 200x200 sheet at 1 m per neuron.
defaults:
  - base_model
  - _self_
trackers:
  single: {scales: [1.0], size: 200}

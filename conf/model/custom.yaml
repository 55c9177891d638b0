# A custom scale set and network size, e.g.
#   python -m pipeline model=custom 'model.trackers.custom.scales=[0.5,2,8,32]' model.trackers.custom.size=64
defaults:
  - base_model
  - _self_
trackers:
  custom: {scales: [0.5, 2.0, 8.0, 32.0], size: 64}

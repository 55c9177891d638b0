# Table I of the paper: its four cities' drives plus KITTI odometry.
defaults:
  - base_data
  - _self_
sources: [paper, kitti]

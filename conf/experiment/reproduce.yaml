# @package _global_
# The paper's Table I protocol on its four cities' drives and KITTI odometry 00-10.
#   make reproduce            (= python -m pipeline experiment=reproduce)
# Data locations: data.paper_drives_root, data.kitti_root, data.kitti_sequences; absent cities
# or sequences are reported as skipped.
defaults:
  - override /data: table1
  - override /model: both
  - override /network: tuned
  - override /logs: light

experiment_name: reproduce
stages: [generate, track, score]
logs:
  max_drives: 2
report:
  speed_ranges: [1, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20]

# KITTI odometry ground truth (poses/XX.txt below kitti_root); absent sequences are skipped.
defaults:
  - base_data
  - _self_
sources: [kitti]
kitti_root: ${project_root:}/../shared/data/kitti
kitti_sequences: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]

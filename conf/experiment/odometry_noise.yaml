# @package _global_
# Robustness to odometry noise (noise_study.md, noise_study_summary.csv, figures/noise_study.png):
#   python -m pipeline experiment=odometry_noise
#   python -m pipeline experiment=odometry_noise report.noise_study.datasets=all
#   python -m pipeline experiment=odometry_noise report.noise_study.speed_white=[0.02,0.05]
# Each noise kind at each level is added to the clean odometry of the Berlin drives (Table I
# protocol) and KITTI 00 (three draws each); the multiscale tracker, the single-scale tracker and
# dead reckoning get the same noisy input and are scored against the clean truth, per true metre.
# The run tracks all of Table I; report.noise_study.datasets names the data sets (Berlin) or
# drives (kitti/00) the study takes, `all` every drive of the run.
# (data.noise.* instead adds noise when simulated city drives are generated.)
defaults:
  - override /data: table1
  - override /model: both
  - override /network: tuned
  - override /logs: "off"

experiment_name: odometry_noise
stages: [generate, track, score]
report:
  noise_study:
    datasets: [Berlin, kitti/00]
    speed_scale: [0.005, 0.01, 0.02, 0.05]       # odometer scale error (fraction)
    speed_white: [0.005, 0.01, 0.02, 0.05]       # white speed noise, fraction of v
    heading_bias: [1.0e-5, 5.0e-5, 1.0e-4, 5.0e-4]  # rad/step
    heading_white: [1.0e-4, 5.0e-4, 1.0e-3, 2.0e-3]  # white heading noise, rad/step
    repeats: 3                                     # noise draws per drive and level

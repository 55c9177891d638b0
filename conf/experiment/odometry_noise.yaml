# @package _global_
# Robustness to odometry noise: the simulated drives' recorded v and w get a 2 % speed scale
# error, white noise and a small heading-rate bias (the clean values stay the ground truth).
#   python -m pipeline experiment=odometry_noise
#   python -m pipeline experiment=odometry_noise data.noise.sigma_w=0.01
experiment_name: odometry_noise
data:
  noise:
    scale_v: 0.02
    sigma_v: 0.1
    bias_w: 0.0005
    sigma_w: 0.002

# Hand-set paper-style default network parameters: the library defaults
# mcan.tracker.DEFAULT_SHEET and mcan.tracker.DEFAULT_RING (not tuned).
# The genetic-algorithm result is conf/network/tuned.yaml (see docs/tuning.md).
sheet: {activation_radius: 4, excitation_radius: 2, gamma: 0.5, phi: 0.002, iterations: 2}
ring: {activation_radius: 4, excitation_radius: 3, gamma: 3.0, phi: 0.005, iterations: 2}

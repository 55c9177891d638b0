# Hand-set paper-style defaults (mcan.tracker.DEFAULT_SHEET / DEFAULT_RING).
sheet: {activation_radius: 4, excitation_radius: 2, gamma: 0.5, phi: 0.002, iterations: 2}
ring: {activation_radius: 4, excitation_radius: 3, gamma: 3.0, phi: 0.005, iterations: 2}

# Network parameters tuned by the genetic algorithm (paper Algorithm 1), target: both.
# Command: python bench/bench_ga.py --write-conf
# Seed: 0; population 24, generations 20, parents 6 x 3 children + elitism, mutation rate 0.5, 300 steps per fitness drive.
# Fitness drives: ring v=0, w~U(+-3.141592653589793) rad/step; sheets v~U(0.0, 20.0) m/step, w~U(+-0.1) rad/step on 4 x 100^2 sheets at [0.25, 1.0, 4.0, 16.0] m.
# Best fitness (-SAD, last generation): ring -1.51602, sheet -202.885.
sheet: {activation_radius: 9, excitation_radius: 3, gamma: 0.7040216906349729, phi: 0.0014895151483439845, iterations: 2}
ring: {activation_radius: 7, excitation_radius: 10, gamma: 0.9964664871808561, phi: 0.00496902611539773, iterations: 2}

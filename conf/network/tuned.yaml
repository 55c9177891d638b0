# Network parameters tuned on the multiscale tracker's own track error (Optuna TPE).
# Command: python bench/tune_floor.py --trials 1 --start tuned_2it --fix sheet.iterations=1 --worst-drive --write-conf
# Seed 0, 1 trials (10 s); objective: the largest worst-drive paper ATE/m over
# simulated drive sets on the embedded Helsinki network and random velocities (bench/tune_floor.py),
# none of them Table I data; four 100x100 sheets at 0.25/1/4/16 m, 360-neuron ring, gain compensation;
# update cost at most 1.5x the previous GA-tuned set (this one: 0.29x).
# Best objective 1.434e-04 (city 3.93e-05, protocol 4.72e-05, slow 6.36e-05, noisy 6.51e-05, spikes 6.53e-05, random 1.43e-04).
# First trial: conf/network/tuned_2it.yaml; not searched: sheet.iterations=1.
sheet: {activation_radius: 10, excitation_radius: 1, gamma: 3.867142972286995, phi: 0.00013796344484426609, iterations: 1}
ring: {activation_radius: 9, excitation_radius: 10, gamma: 18.484244738241753, phi: 0.0005789555590654178, iterations: 1}

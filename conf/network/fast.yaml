# Network parameters tuned on the multiscale tracker's own track error (Optuna TPE).
# Command: python bench/tune_floor.py --trials 200 --timeout 660 --max-step-cost 1.1 --worst-drive --fix sheet.iterations=1 --start tuned --write-conf --conf-name fast
# Seed 0, 200 trials (557 s); objective: the largest worst-drive paper ATE/m over
# simulated drive sets on the embedded Helsinki network and random velocities (bench/tune_floor.py),
# none of them Table I data; four 100x100 sheets at 0.25/1/4/16 m, 360-neuron ring, gain compensation;
# update cost at most 1.5x the previous GA-tuned set (this one: 0.26x); step cost at most 1.1x network=default (this one: 0.84x, bench/tune_floor.py step_cost).
# Best objective 8.876e-05 (city 8.88e-05, protocol 6.62e-05, slow 8.52e-05, noisy 6.08e-05, spikes 7.09e-05, random 8.22e-05).
# First trial: conf/network/tuned.yaml; not searched: sheet.iterations=1.
sheet: {activation_radius: 5, excitation_radius: 1, gamma: 9.83406007234792, phi: 0.000575660038080241, iterations: 1}
ring: {activation_radius: 1, excitation_radius: 12, gamma: 9.427539539109972, phi: 0.0009177160004976586, iterations: 1}

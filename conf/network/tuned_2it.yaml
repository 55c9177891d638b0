# Network parameters tuned on the multiscale tracker's own track error (Optuna TPE).
# Command: python bench/tune_floor.py --trials 120 --max-cost 1.0 --timeout 1800 --write-conf
# (written as conf/network/tuned.yaml, the shipped set until one sheet iteration per step replaced it:
# this one is the slower preset, network=tuned_2it, docs/tuning.md "Accuracy against speed").
# Seed 0, 120 trials (143 s); objective: the largest mean paper ATE/m over
# simulated drive sets on the embedded Helsinki network and random velocities (bench/tune_floor.py),
# none of them Table I data; four 100x100 sheets at 0.25/1/4/16 m, 360-neuron ring, gain compensation;
# update cost at most 1x the previous GA-tuned set (this one: 0.44x).
# Best objective 7.087e-05 (city 5.71e-05, protocol 4.00e-05, slow 5.54e-05, noisy 5.03e-05, spikes 4.55e-05, random 7.09e-05).
sheet: {activation_radius: 10, excitation_radius: 1, gamma: 3.867142972286995, phi: 0.00013796344484426609, iterations: 2}
ring: {activation_radius: 9, excitation_radius: 10, gamma: 18.484244738241753, phi: 0.0005789555590654178, iterations: 1}

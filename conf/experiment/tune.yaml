# @package _global_
# Genetic-algorithm tuning (paper Algorithm 1: 24 genomes x 20 generations) of the ring and
# the sheets, then tracking and scoring of the default drive set with the tuned parameters.
#   make tune                 (= python -m pipeline experiment=tune)
# The tuned parameters land in <run>/tune/tuned_network.yaml; copy it to conf/network/ to ship it.
defaults:
  - override /ga: paper

experiment_name: tune
stages: [generate, tune, track, score]

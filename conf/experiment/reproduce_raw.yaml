# @package _global_
# Table I with the paper's network dynamics and no gain compensation: the commanded shift is
# fed to the networks as is, as in the paper's implementation (compare with experiment=reproduce).
#   python -m pipeline experiment=reproduce_raw
defaults:
  - reproduce

experiment_name: reproduce_raw
model:
  compensate_gain: false

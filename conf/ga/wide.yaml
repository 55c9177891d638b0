# Gene ranges wide enough to hold the shipped parameters (conf/network/tuned.yaml: sheet gamma 3.87,
# ring gamma 18.5), with the paper's algorithm settings (24 genomes x 20 generations). The
# paper's ranges (ga=paper) cap gamma at 1; docs/tuning.md compares what each choice gives.
#   make tune ARGS='ga=wide'
defaults:
  - paper
  - _self_
ring_genes:
  - {name: activation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: excitation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: gamma, kind: float, low: 0.0, high: 25.0, sigma: 2.5}
  - {name: phi, kind: float, low: 1.0e-5, high: 5.0e-3, sigma: 5.0e-4}
sheet_genes:
  - {name: activation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: excitation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: gamma, kind: float, low: 0.0, high: 5.0, sigma: 0.5}
  - {name: phi, kind: float, low: 1.0e-5, high: 5.0e-3, sigma: 5.0e-4}

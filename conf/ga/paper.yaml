# The paper's GA settings (section IV-A, Algorithm 1): 24 genomes, 20 generations, top 25 %
# as parents, three children each; gene ranges A, E in [1, 10], gamma in [0, 1], phi in [1e-5, 5e-3].
defaults:
  - base_ga
  - _self_
population: 24
generations: 20
parent_fraction: 0.25
children_per_parent: 3
mutation_rate: 0.5
steps: 300
ring_w_max: 3.141592653589793
sheet_v_range: [0.0, 20.0]
sheet_w_max: 0.1
n_jobs: -1
target: both
sheet_genes:
  - {name: activation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: excitation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: gamma, kind: float, low: 0.0, high: 1.0, sigma: 0.1}
  - {name: phi, kind: float, low: 1.0e-5, high: 5.0e-3, sigma: 5.0e-4}
ring_genes:
  - {name: activation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: excitation_radius, kind: int, low: 1, high: 10, sigma: 1.0}
  - {name: gamma, kind: float, low: 0.0, high: 1.0, sigma: 0.1}
  - {name: phi, kind: float, low: 1.0e-5, high: 5.0e-3, sigma: 5.0e-4}

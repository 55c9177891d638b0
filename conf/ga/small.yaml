# A quick GA for smoke runs: 8 genomes, 3 generations, short fitness drives.
defaults:
  - paper
  - _self_
population: 8
generations: 3
steps: 100

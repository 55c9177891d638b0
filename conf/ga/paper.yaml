# The paper's GA (section IV-A, Algorithm 1): 24 genomes, 20 generations, top 25 % as parents,
# three children each; genes A, E in [1, 10], gamma in [0, 1], phi in [1e-5, 5e-3]; 300 steps per
# fitness drive. These are the schema's defaults (mcan.ga.GASettings, mcan.ga.PAPER_GENES and
# pipeline.config.schema.GAConf), so this file only names them. Workers: the compute group.
defaults:
  - base_ga
  - _self_

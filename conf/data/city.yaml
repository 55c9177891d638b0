# City-scale simulation on the street network chosen by the `city` group.
defaults:
  - base_data
  - _self_
sources: [city]
n_drives: 3
length_km: 10.0
dt: 1.0

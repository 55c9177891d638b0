# Paper city preset: drivable network within 5 km of the paper's centre (10 km x 10 km),
# downloaded with osmnx on first use and cached, offline afterwards.
defaults:
  - base_city
  - _self_
name: brisbane
source: brisbane
center: [-27.470125, 153.021072]
radius_m: 5000

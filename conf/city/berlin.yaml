# Paper city preset: drivable network within 5 km of the paper's centre (10 km x 10 km),
# downloaded with osmnx on first use and cached, offline afterwards.
defaults:
  - base_city
  - _self_
name: berlin
source: berlin
center: [52.520008, 13.404954]
radius_m: 5000

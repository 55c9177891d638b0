# Paper city preset: drivable network within 5 km of the paper's centre (10 km x 10 km),
# downloaded with osmnx on first use and cached, offline afterwards.
defaults:
  - base_city
  - _self_
name: newyork
source: newyork
center: [40.730610, -73.935242]
radius_m: 5000

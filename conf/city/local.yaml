# A local map file: city=local city.source=/path/to/map.osm.pbf (or .osm, .graphml)
defaults:
  - base_city
  - _self_
name: local
source: ???
allow_download: false

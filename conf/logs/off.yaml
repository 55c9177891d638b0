# No MCAP / Rerun files.
defaults:
  - base_logs
  - _self_
level: "off"
mcap: false
rerun: false

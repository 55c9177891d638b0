# Poses and velocities only (no activity snapshots).
defaults:
  - base_logs
  - _self_
level: light

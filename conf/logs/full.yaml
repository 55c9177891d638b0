# Everything: velocities, poses, error, active scale, ring and sheet snapshots every 10 steps.
defaults:
  - base_logs
  - _self_
level: full
snapshot_every: 10

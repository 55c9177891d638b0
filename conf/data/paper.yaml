# The paper's City Scale Navigation drives under its Table I protocol (seeded U(0, 20) speeds,
# first 1000 steps); one folder per city below paper_drives_root; absent cities are skipped.
defaults:
  - base_data
  - _self_
sources: [paper]
paper_drives_root: ${project_root:}/../shared/data/csn-paper
paper_paths: {Berlin: 18, Tokyo: 4, Brisbane: 7, NewYork: 7}
paper_seed_multipliers: {Berlin: 1, Tokyo: 2, Brisbane: 3, NewYork: 4}

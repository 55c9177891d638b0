# Recorded odometry from a plain CSV table, one row per sample:
#   python -m pipeline data=csv data.file=/path/to/odom.csv [data.truth_file=/path/to/truth.csv]
# Either t, v, w (forward speed in m/s, yaw rate in rad/s, integrated over each interval by
# twist_rule) or t, x, y[, heading] (metres, radians counter-clockwise from +x; pose differences).
# t is in time_unit (s, ms, us or ns); rename columns with data.columns.<name>=<header>.
defaults:
  - base_data
  - _self_
sources: [csv]
file: ???
truth_file: null          # optional ground truth, t, x, y[, heading] with the same column names
columns: {t: t, v: v, w: w, x: x, y: y, heading: heading}
time_unit: s
twist_rule: trapezoid
max_gap_s: 1.0            # longest interval between two odometry rows (s)
truth_max_gap_s: 2.5      # longest truth interval interpolated (s); poses in longer ones are not scored

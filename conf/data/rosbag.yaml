# Recorded robot odometry from a ROS 1 bag or a ROS 2 bag (MCAP or sqlite3 storage; no ROS install needed):
#   python -m pipeline data=rosbag data.bag=/path/to/bag data.odom_topic=/odom [data.truth_topic=/ground_truth]
# Each interval between two odometry messages is one step: v = distance (m), w = heading change
# (rad) over it, from the twist (linear.x, angular.z integrated by twist_rule) or, with
# odom_from=pose, from pose differences; the drive table keeps the real stamps in t.
# Without truth_topic, scores compare against the odometry's own dead reckoning (report says so).
defaults:
  - base_data
  - _self_
sources: [rosbag]
bag: ???                  # ROS 1 .bag, rosbag2 folder (metadata.yaml + .mcap/.db3), or a single .mcap or .db3 file
odom_topic: /odom         # as recorded (odom without a slash is fine); nav_msgs/msg/Odometry, geometry_msgs/msg/TwistStamped or TwistWithCovarianceStamped
odom_from: twist          # twist | pose
truth_topic: null         # nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped or PoseWithCovarianceStamped
stamps: header            # header (header.stamp) | log (the bag's receive time)
twist_rule: trapezoid     # trapezoid | previous | next: how a twist sample covers an interval
max_gap_s: 1.0            # longest allowed interval between two odometry messages (s); null: no limit

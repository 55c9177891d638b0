# Recorded robot odometry from a ROS 1 bag or a ROS 2 bag (MCAP or sqlite3 storage; no ROS install needed):
#   python -m pipeline data=rosbag data.bag=/path/to/bag data.odom_topic=/odom [data.truth_topic=/ground_truth]
# Each interval between two odometry messages is one step: v = distance (m), w = heading change
# (rad) over it, from the twist (linear.x, angular.z integrated by twist_rule) or, with
# odom_from=pose, from pose differences; the drive table keeps the real stamps in t.
# Without truth_topic, scores compare against the odometry's own dead reckoning (report says so).
# Ground truth (truth_topic), interpolated at the odometry stamps:
#   nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, or geometry_msgs/msg/PoseWithCovarianceStamped
#     (AMCL's /amcl_pose, often 0.5-2 Hz): used in its own frame (map) with its own heading;
#     the median horizontal std of its pose covariance goes into the drive's meta and the report;
#   sensor_msgs/msg/NavSatFix (GPS): fixes with status < 0 dropped, projected to metres east/north
#     (transverse Mercator centred on the first fix), then moved into the odometry's frame by the
#     least-squares rotation + translation onto the odometry's dead reckoning over the first
#     truth_align_m metres; its heading is its track's; median position_covariance std reported.
# The truth's own intervals are not held to max_gap_s: poses inside truth intervals longer than
# truth_max_gap_s are kept but not scored (the report lists the scored pose ranges).
defaults:
  - base_data
  - _self_
sources: [rosbag]
bag: ???                  # ROS 1 .bag, rosbag2 folder (metadata.yaml + .mcap/.db3), or a single .mcap or .db3 file
odom_topic: /odom         # as recorded (odom without a slash is fine); nav_msgs/msg/Odometry, geometry_msgs/msg/TwistStamped or TwistWithCovarianceStamped
odom_from: twist          # twist | pose
truth_topic: null         # nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, PoseWithCovarianceStamped or sensor_msgs/msg/NavSatFix
stamps: header            # header (header.stamp) | log (the bag's receive time)
twist_rule: trapezoid     # trapezoid | previous | next: how a twist sample covers an interval
max_gap_s: 1.0            # longest allowed interval between two odometry messages (s); null: no limit
truth_max_gap_s: 2.5      # longest truth interval interpolated and scored (s); null: no limit
truth_align_m: 50.0       # NavSatFix truth: metres of odometry travel it is fitted over; null: the whole drive

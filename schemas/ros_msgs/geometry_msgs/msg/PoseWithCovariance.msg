# geometry_msgs/msg/PoseWithCovariance (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
Pose pose
float64[36] covariance

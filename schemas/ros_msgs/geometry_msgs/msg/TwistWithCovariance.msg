# geometry_msgs/msg/TwistWithCovariance (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
Twist twist
float64[36] covariance

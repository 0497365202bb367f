# nav_msgs/msg/Odometry (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist

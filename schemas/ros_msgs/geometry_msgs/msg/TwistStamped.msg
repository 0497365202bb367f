# geometry_msgs/msg/TwistStamped (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
std_msgs/Header header
Twist twist

# geometry_msgs/msg/Pose (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
Point position
Quaternion orientation

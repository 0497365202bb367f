# geometry_msgs/msg/Quaternion (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
float64 x 0
float64 y 0
float64 z 0
float64 w 1

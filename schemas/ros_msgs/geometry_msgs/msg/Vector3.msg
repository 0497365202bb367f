# geometry_msgs/msg/Vector3 (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
float64 x
float64 y
float64 z

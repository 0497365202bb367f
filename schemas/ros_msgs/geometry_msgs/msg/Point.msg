# geometry_msgs/msg/Point (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
float64 x
float64 y
float64 z

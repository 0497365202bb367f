# geometry_msgs/msg/Twist (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
Vector3  linear
Vector3  angular

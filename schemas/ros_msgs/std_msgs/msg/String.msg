# std_msgs/msg/String (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
string data

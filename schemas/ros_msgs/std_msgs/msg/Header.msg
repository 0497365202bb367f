# std_msgs/msg/Header (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
builtin_interfaces/Time stamp
string frame_id

# builtin_interfaces/msg/Time (ROS 2 Jazzy interface definition; field declarations only, comments dropped).
int32 sec
uint32 nanosec

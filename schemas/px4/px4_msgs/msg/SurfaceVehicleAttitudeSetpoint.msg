# px4_msgs/msg/SurfaceVehicleAttitudeSetpoint: a rover's yaw setpoint.
# Fields as PX4-Autopilot msg/SurfaceVehicleAttitudeSetpoint.msg (commit 76709897694e);
# the gateway sends NaN (no heading target: the yaw rate is what is followed).
uint64 timestamp     # us since PX4's boot (PX4 overwrites it on receipt)
float32 yaw_setpoint # rad in NED, clockwise from north

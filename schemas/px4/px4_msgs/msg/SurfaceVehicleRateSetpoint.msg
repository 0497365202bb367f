# px4_msgs/msg/SurfaceVehicleRateSetpoint: a rover's yaw-rate setpoint.
# Fields as PX4-Autopilot msg/SurfaceVehicleRateSetpoint.msg (commit 4fcd3bccd474).
uint64 timestamp          # us since PX4's boot (PX4 overwrites it on receipt)
float32 yaw_rate_setpoint # rad/s about NED's z (down): positive turns clockwise

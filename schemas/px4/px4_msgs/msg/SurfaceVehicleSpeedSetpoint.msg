# px4_msgs/msg/SurfaceVehicleSpeedSetpoint: a rover's speed setpoint.
# Fields as PX4-Autopilot msg/SurfaceVehicleSpeedSetpoint.msg (commit 76709897694e).
uint64 timestamp     # us since PX4's boot (PX4 overwrites it on receipt)
float32 speed_body_x # m/s forward (negative: backwards)
float32 speed_body_y # m/s to the right; NaN unless the rover is omnidirectional

# px4_msgs/msg/OffboardControlMode: which offboard setpoints PX4 follows (proof of life).
# Fields as PX4-Autopilot msg/OffboardControlMode.msg (commit 88be86749c); the gateway
# sets velocity only. Field names and types define the RIHS01 hash; keep them exact.
uint64 timestamp  # us since PX4's boot (PX4 overwrites it on receipt)
bool position
bool velocity
bool acceleration
bool attitude
bool body_rate
bool thrust_and_torque
bool direct_actuator

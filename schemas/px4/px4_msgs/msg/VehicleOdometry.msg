# px4_msgs/msg/VehicleOdometry: PX4's estimate, the gateway's state.
# Fields and constants as PX4-Autopilot msg/versioned/VehicleOdometry.msg (commit
# 3affad86eb48, MESSAGE_VERSION 0). Constants do not enter the RIHS01 hash; field names
# and types do.
uint32 MESSAGE_VERSION = 0

uint64 timestamp         # us since PX4's boot: when the estimate was published
uint64 timestamp_sample  # us since PX4's boot: when it was measured

uint8 pose_frame
uint8 POSE_FRAME_UNKNOWN = 0
uint8 POSE_FRAME_NED = 1
uint8 POSE_FRAME_FRD = 2

float32[3] position  # m in pose_frame; NaN if unknown
float32[4] q         # FRD body to pose_frame, Hamilton (w, x, y, z); q[0] NaN if unknown

uint8 velocity_frame
uint8 VELOCITY_FRAME_UNKNOWN = 0
uint8 VELOCITY_FRAME_NED = 1
uint8 VELOCITY_FRAME_FRD = 2
uint8 VELOCITY_FRAME_BODY_FRD = 3

float32[3] velocity          # m/s in velocity_frame; NaN if unknown
float32[3] angular_velocity  # rad/s in the FRD body frame; NaN if unknown

float32[3] position_variance
float32[3] orientation_variance
float32[3] velocity_variance

uint8 reset_counter
int8 quality

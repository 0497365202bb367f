"""Configuration of the ROS 2 adapter (adapters/ros2_zenoh.py): a ROS 2 robot over rmw_zenoh.

Schema evolution as schemas/config.py: new fields always get defaults.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

import msgspec
from roverguard.schemas.zenoh import ZenohConfig

# A fully qualified ROS 2 topic name (design.ros2.org "Topic and Service name mapping"):
# /-separated tokens of letters, digits and underscores, not starting with a digit.
RosTopic = Annotated[
    str,
    msgspec.Meta(
        min_length=2,
        max_length=200,
        pattern=r"^(/[A-Za-z_][A-Za-z0-9_]*)+(?!\n)$",
        description="fully qualified ROS 2 topic name, e.g. /cmd_vel",
    ),
]
RosName = Annotated[
    str, msgspec.Meta(min_length=1, max_length=100, pattern=r"^[A-Za-z_][A-Za-z0-9_]*(?!\n)$")
]
FrameId = Annotated[
    str, msgspec.Meta(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_./-]+(?!\n)$")
]
VelocityType = Literal["twist", "twist_stamped"]
"""geometry_msgs/msg/Twist or geometry_msgs/msg/TwistStamped (Nav2 Jazzy's
``enable_stamped_cmd_vel``)."""


def _ros_router_session() -> ZenohConfig:
    # rmw_zenoh's nodes find each other through the router rmw_zenohd on
    # tcp/localhost:7447; a program that is not a ROS node joins it as a client
    # (the router forwards to clients), scouting off.
    return ZenohConfig(mode="client", connect=["tcp/127.0.0.1:7447"])


class Ros2Config(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``[ros2]``: guard a ROS 2 robot's velocity commands over rmw_zenoh.

    The untrusted controller (e.g. Nav2) publishes on ``cmd_topic``; the gateway
    publishes its decision (the checked command or the fallback) on ``safe_topic``, the
    topic the base driver listens to. The state is ``odom_topic`` (nav_msgs/Odometry):
    the pose in ``odom_frame`` (the plan's frame: x east, y north, z up, as REP-103/105),
    the twist in ``base_frame``.
    """

    enabled: bool = True
    # The Zenoh session ([ros2.zenoh], the fields of [zenoh]; prefix and encoding unused).
    zenoh: ZenohConfig = msgspec.field(default_factory=_ros_router_session)
    # ROS_DOMAIN_ID of the robot's nodes: the first part of every key.
    domain_id: Annotated[int, msgspec.Meta(ge=0, le=232)] = 0
    # The gateway's node, as `ros2 node list` shows it.
    node_name: RosName = "roverguard"
    node_namespace: Annotated[
        str, msgspec.Meta(pattern=r"^/([A-Za-z_][A-Za-z0-9_/]*[A-Za-z0-9_])?(?!\n)$")
    ] = "/"
    # The controller's velocity commands (subscribed) and their type.
    cmd_topic: RosTopic = "/cmd_vel"
    cmd_type: VelocityType = "twist"
    # The checked commands (published), for the base driver, and their type.
    safe_topic: RosTopic = "/cmd_vel_safe"
    safe_type: VelocityType = "twist"
    # The robot's odometry (subscribed).
    odom_topic: RosTopic = "/odom"
    # Odometry's header.frame_id must be ``odom_frame``, and its child_frame_id
    # ``base_frame`` (also the frame_id of TwistStamped commands, in and out; an empty
    # frame_id in is accepted).
    odom_frame: Annotated[FrameId, msgspec.Meta(description="the pose's: the plan's")] = "odom"
    base_frame: Annotated[FrameId, msgspec.Meta(description="the twist's")] = "base_link"
    # Keys end in the RIHS01 type hash (rmw_zenoh on Iron and later); false: in
    # TypeHashNotSupported (older publishers).
    type_hashes: bool = True
    # The history depth the gateway's publisher and subscriptions announce.
    qos_depth: Annotated[int, msgspec.Meta(ge=1, le=10_000)] = 10
    # Error bounds of the sensed state (max-norm half-widths): at least these; with
    # ``covariance_sigmas`` > 0, at least that many standard deviations of the
    # odometry's own covariance (x, y variance for the position, the forward
    # velocity's for the speed). A covariance entry of -1 (unknown, REP-145-style) or
    # a non-finite one rejects the state when covariances are used.
    pos_err_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e3, description="m")] = 0.0
    v_err_mps: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e2, description="m/s")] = 0.0
    covariance_sigmas: Annotated[
        float, msgspec.Meta(ge=0.0, le=10.0, description="standard deviations; 0: not used")
    ] = 0.0
    # A backward speed up to this is read as 0 with this much speed error (odometry
    # noise at standstill); a faster reverse motion rejects the state (the model's v is
    # never negative).
    max_reverse_mps: Annotated[float, msgspec.Meta(ge=0.0, le=1.0, description="m/s")] = 0.05
    # How far an odometry header.stamp may be from the true measurement time on the
    # gateway's wall clock (clock sync between the robot's computer and this one).
    odom_stamp_err_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0, description="s")] = 0.0
    # The published speed is the command's profile this far ahead (as MAVLink's
    # command_lead_s: half the re-send gap centres the speed target's error).
    command_lead_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0, description="s")] = 0.01

    def __post_init__(self) -> None:
        topics = {
            "cmd_topic": self.cmd_topic,
            "safe_topic": self.safe_topic,
            "odom_topic": self.odom_topic,
        }
        if len(set(topics.values())) != 3:
            raise ValueError(
                f"`cmd_topic`, `safe_topic` and `odom_topic` must differ, got {topics}"
            )
        if re.search(r"//", self.node_namespace):
            raise ValueError(f"`node_namespace` {self.node_namespace!r}: empty token")

"""The ROS 2 adapter: the gateway between a ROS 2 controller and the base driver, over rmw_zenoh.

The controller (Nav2's controller server, teleop, a script) publishes velocity commands
on ``cmd_topic`` (``/cmd_vel``); the base driver listens on ``safe_topic``
(``/cmd_vel_safe``) and hears only the gateway. The state is ``odom_topic``
(nav_msgs/Odometry). Every sample speaks rmw_zenoh's wire format (adapters/ros_wire.py:
keys with the RIHS01 type hash, CDR, the 33-byte attachment), and the gateway announces
itself with liveliness tokens (a node ``NN``, its subscriptions ``MS``, its publisher
``MP``), so ``ros2 node list`` / ``ros2 topic info -v`` show it. Configuration:
``[ros2]`` (schemas/ros2.py). The adapter maps, routes and counts; it decides nothing
(adapters/base.py).

Velocity commands (controller -> gateway), mapped to the model's (k, a)
---------------------------------------------------------------------
ROS's base frame (REP-103) is x forward, y left, z up: a positive ``angular.z`` turns
left, as the model's k > 0 (docs/model.md "Frame and variables": yaw rate = k v,
counter-clockwise). With v_cmd = ``linear.x``, psi_dot = ``angular.z`` and v the
gateway's latest sensed speed, the mapping is the MAVLink side's
(adapters/mavlink_mapping.py ``intent``), written once there:

    k = psi_dot / v_cmd   (k = 0 when v_cmd = 0 and psi_dot = 0)
    a = clamp((v_cmd - v) / T, -B, A)

The model's robot holds the curvature k through the cycle while its speed ramps from v
towards v_cmd, reaching it after T unless clamped (docs/model.md "Plant": x' = v (k y -
1), y' = -v k x, v' = a). The curvature is the controller's path, psi_dot / v_cmd: a
Nav2 controller (DWB, Regulated Pure Pursuit, MPPI's diff-drive model) picks (v, w) on
an arc of that curvature. The sensed speed is *not* used for k: at v_cmd = 0 there is
no arc to follow whatever the robot's speed, and k = psi_dot / v_sensed would turn a
"stop and rotate" into a braking arc the controller never asked for.

Rejected (reported as malformed: the gateway answers with the fallback):
- turning in place, ``angular.z`` != 0 at ``linear.x`` = 0 (Nav2's rotation shim,
  spin recoveries): not a Dubins motion, not representable;
- reverse, ``linear.x`` < 0 (Nav2's backup): the model's v is never negative;
- a lateral velocity, ``linear.y`` != 0 (holonomic motion models): not an arc;
- non-finite fields, a TwistStamped whose frame_id is neither empty nor ``base_frame``,
  no sensed state yet, a sample without rmw_zenoh's attachment, an undecodable payload.
``linear.z``, ``angular.x``, ``angular.y`` are ignored (no control of a ground robot
acts on them; the published command never carries them).
The Setpoint names ``port.current_waypoint()`` and is stamped with the attachment's
source timestamp (the controller's wall clock at publication, ns since the epoch), so
the engine's age and skew rules apply to the controller's own time.

State (base driver / localisation -> gateway)
---------------------------------------------
nav_msgs/Odometry: ``header.frame_id`` must be ``odom_frame`` (the plan's frame; REP-103
and REP-105: x east, y north, z up, the model's ENU) and ``child_frame_id``
``base_frame``. east = ``pose.pose.position.x``, north = ``.y``; psi = the quaternion's
yaw, atan2(2 (w z + x y), 1 - 2 (y^2 + z^2)), counter-clockwise from +x as the model's
psi; v = ``twist.twist.linear.x`` (the forward speed, in the base frame); a backward
speed down to ``-max_reverse_mps`` is read as 0 with that much speed error, a faster one
rejects the state. The stamp is ``header.stamp`` (the measurement time; ROS time is the
wall clock unless the robot runs on simulated time, whose stamps the engine then
rejects as stale), its error ``odom_stamp_err_s``. Error bounds: ``pos_err_m`` and
``v_err_mps``, raised to ``covariance_sigmas`` standard deviations of the odometry's
covariance when that is > 0 (position: the larger of the x and y variances, as a
max-norm half-width; speed: the twist's x variance).

Commands (gateway -> base driver): the execution contract
---------------------------------------------------------
Every command (accepted or fallback) becomes the command in force (schemas/messages.py
Command) and is published on ``safe_topic`` at once, then re-sent at each odometry
sample and, when odometry is late, at least every T/2 and every ``yaw_rate_hold_s`` / 2
(``resend_interval_ns``, as adapters/mavlink_bridge.py does): ``linear.x`` = the profile v(t) = max(0, v_basis + a (t - decided)) at t = now +
``command_lead_s`` (at most the engine's speed cap, when it has one), ``angular.z`` = k
times that same speed. So every published Twist has angular.z / linear.x = k exactly: a
base driver that tracks wheel speeds (diff_drive_controller turns (v, w) into left and
right wheel speeds v -+ w b / 2) drives the checked curvature at whatever speed it
reaches, a fallback's speed falls at the braking rate instead of holding, and at v = 0
the turn rate is 0 (no turning in place). Mapping a published Twist back through the
table above gives the checked k, and a whenever the speed was not capped. Once the
command in force has expired (``valid_until_ns``) with no new one, the gateway publishes
a stop (all zero) at each re-send until a new command comes (counted ``expired_stops``).
Accepted commands are re-encoded this way, never forwarded as received.

Only the gateway may publish ``safe_topic``: the README's "Guarding a ROS 2 robot"
and deploy/zenoh/ros2-acl.json5 keep every other session off its key. The adapter
watches the liveliness tokens and counts other publishers of ``safe_topic``
(``foreign_safe_publishers`` in its report).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import zenoh
from roverguard.adapters import ros_wire
from roverguard.adapters.base import GatewayPort, resend_interval_ns
from roverguard.adapters.mavlink_mapping import MavlinkError, Sensed, profile_speed
from roverguard.adapters.mavlink_mapping import intent as model_intent
from roverguard.adapters.zenoh_bridge import MAX_MESSAGE_BYTES, AdapterSession
from roverguard.monitor.frames import wrap_pi, yaw_rate_from_curvature
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord
from roverguard.schemas.ros2 import Ros2Config

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
VELOCITY_TYPES = {"twist": TWIST, "twist_stamped": TWIST_STAMPED}

QUATERNION_NORM_TOLERANCE = 1e-3
"""How far from 1 an odometry quaternion's norm may be (it is normalised): a larger
error is a broken message, not rounding."""
MAX_STAMP_ERR_NS = 10**12  # StateSample.stamp_err_ns's bound

# Entity ids within the gateway's node (any distinct numbers; rmw_zenoh counts up).
NODE_ID = 0
CMD_SUBSCRIPTION_ID = 1
ODOM_SUBSCRIPTION_ID = 2
SAFE_PUBLISHER_ID = 3


class Ros2Error(Exception):
    """An unmappable message or a bad configuration; says what, where and why."""


# -- mapping: pure functions ------------------------------------------------------------
class Velocity(NamedTuple):
    """The fields of a velocity command the mapping reads (base frame, REP-103)."""

    linear_x: float
    linear_y: float
    angular_z: float


def velocity_of(message: Any, typename: str, base_frame: str) -> Velocity:
    """The velocity of a decoded Twist or TwistStamped; a TwistStamped must be in the
    base frame (or leave frame_id empty)."""
    twist = message
    if typename == TWIST_STAMPED:
        frame = message.header.frame_id
        if frame not in ("", base_frame):
            raise Ros2Error(
                f"{typename}: header.frame_id {frame!r}: expected {base_frame!r} (the base "
                "frame) or empty"
            )
        twist = message.twist
    return Velocity(float(twist.linear.x), float(twist.linear.y), float(twist.angular.z))


def velocity_setpoint(
    velocity: Velocity, v_sensed: float, params: ModelParams
) -> tuple[float, float]:
    """(k, a) of a velocity command (module docstring table); Ros2Error for anything the
    model cannot represent."""
    where = "velocity command"
    for name, value in velocity._asdict().items():
        if not math.isfinite(value):
            raise Ros2Error(f"{where}: `{name}` must be finite, got {value!r}")
    if velocity.linear_y != 0.0:
        raise Ros2Error(
            f"{where}: lateral velocity linear.y = {velocity.linear_y:.3g} m/s is not "
            "representable (not an arc)"
        )
    try:  # intent reads only the sensed v
        mapped = model_intent(
            "twist", velocity.linear_x, velocity.angular_z, Sensed(yaw=0.0, v=v_sensed), params
        )
    except MavlinkError as error:  # the shared mapping's words, with the ROS names
        text = (
            str(error)
            .replace("commanded forward speed", "linear.x")
            .replace("yaw rate", "angular.z")
        )
        raise Ros2Error(f"{where}: {text}") from None
    return mapped.k, mapped.a


def quaternion_yaw_enu(x: float, y: float, z: float, w: float) -> float:
    """The yaw (rad, counter-clockwise from +x, in (-pi, pi]) of a ROS quaternion
    (x, y, z, w), normalised first; Ros2Error if it is not a rotation."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise Ros2Error(
            f"{ODOMETRY}: pose orientation (x, y, z, w) = ({x}, {y}, {z}, {w}) is not a unit "
            "quaternion"
        )
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return wrap_pi(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class OdometryState(NamedTuple):
    """An Odometry message in the model's terms (ENU pose, speed, error bounds, stamp)."""

    east: float
    north: float
    psi: float
    v: float
    pos_err: float
    v_err: float
    stamp_ns: int


def _sigma_bound(where: str, variances: list[float], sigmas: float) -> float:
    for value in variances:
        if not math.isfinite(value) or value < 0.0:
            raise Ros2Error(f"{where}: variance {value!r} is unknown or invalid")
    return sigmas * math.sqrt(max(variances))


def odometry_state(message: Any, config: Ros2Config) -> OdometryState:
    """Odometry as (ENU pose, forward speed, bounds, stamp); module docstring, State."""
    where = ODOMETRY
    if message.header.frame_id != config.odom_frame:
        raise Ros2Error(
            f"{where}: header.frame_id {message.header.frame_id!r}: expected "
            f"{config.odom_frame!r} (the plan's frame)"
        )
    if message.child_frame_id != config.base_frame:
        raise Ros2Error(
            f"{where}: child_frame_id {message.child_frame_id!r}: expected "
            f"{config.base_frame!r} (the twist's frame)"
        )
    stamp = message.header.stamp
    stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    if stamp_ns <= 0:
        raise Ros2Error(f"{where}: header.stamp {stamp.sec}.{stamp.nanosec:09d} is not a time")
    position = message.pose.pose.position
    q = message.pose.pose.orientation
    east, north = float(position.x), float(position.y)
    v_raw = float(message.twist.twist.linear.x)
    for name, value in (("position.x", east), ("position.y", north), ("linear.x", v_raw)):
        if not math.isfinite(value):
            raise Ros2Error(f"{where}: `{name}` must be finite, got {value!r}")
    psi = quaternion_yaw_enu(float(q.x), float(q.y), float(q.z), float(q.w))
    pos_err, v_err = config.pos_err_m, config.v_err_mps
    if config.covariance_sigmas > 0.0:
        pose_cov, twist_cov = message.pose.covariance, message.twist.covariance
        pos_err = max(
            pos_err,
            _sigma_bound(
                f"{where} pose.covariance",
                [float(pose_cov[0]), float(pose_cov[7])],
                config.covariance_sigmas,
            ),
        )
        v_err = max(
            v_err,
            _sigma_bound(
                f"{where} twist.covariance", [float(twist_cov[0])], config.covariance_sigmas
            ),
        )
    v = v_raw
    if v < 0.0:
        if -v > config.max_reverse_mps:
            raise Ros2Error(
                f"{where}: moving backwards at {-v:.3g} m/s (more than max_reverse_mps = "
                f"{config.max_reverse_mps}): the model's v is never negative"
            )
        v, v_err = 0.0, max(v_err, -v)  # the true speed lies within [0 - v_err, 0 + v_err]
    return OdometryState(east, north, psi, v, pos_err, v_err, stamp_ns)


def executed_velocity(
    command: Command, now_ns: int, *, lead_ns: int, period_s: float, speed_cap: float
) -> tuple[float, float]:
    """(linear.x, angular.z) that make the base driver execute ``command`` from ``now_ns``
    (monotonic) on: the profile speed at now + lead (at most ``speed_cap`` when > 0) and
    k times it; a stop once the command has expired (module docstring, Commands)."""
    if now_ns >= command.valid_until_ns:
        return (0.0, 0.0)
    speed = profile_speed(command, now_ns + lead_ns, period_s)
    if speed_cap > 0.0:
        speed = min(speed, speed_cap)
    turn = yaw_rate_from_curvature(command.k, speed)
    return (speed, 0.0 if turn == 0.0 else turn)  # never -0.0 on the wire


# -- the adapter ------------------------------------------------------------------------
class Ros2Bridge:
    """The ROS 2 adapter (adapters.base.Adapter): see the module docstring."""

    name = "ros2"

    def __init__(
        self,
        config: Ros2Config,
        engine: EngineConfig,
        *,
        session: zenoh.Session | None = None,
        base_dir: Path | str | None = None,
        types: ros_wire.RosTypes | None = None,
    ) -> None:
        self.config = config
        self.params = engine.params
        self._vehicle = engine.vehicle
        self._speed_cap = engine.speed_cap_mps
        self._session = AdapterSession(config.zenoh, session, base_dir)
        self.types = types or ros_wire.RosTypes()
        self.cmd_type = VELOCITY_TYPES[config.cmd_type]
        self.safe_type = VELOCITY_TYPES[config.safe_type]

        def key(topic: str, typename: str) -> str:
            type_hash = self.types.type_hash(typename) if config.type_hashes else None
            return ros_wire.topic_key(config.domain_id, topic, typename, type_hash)

        self.keys = {
            "cmd": key(config.cmd_topic, self.cmd_type),
            "odom": key(config.odom_topic, ODOMETRY),
            "safe": key(config.safe_topic, self.safe_type),
        }
        self._port: GatewayPort | None = None
        self._declared: list[Any] = []
        self._publisher: Any = None
        self._gid = bytes(ros_wire.GID_SIZE)
        self.tokens: dict[str, str] = {}
        self._publish_lock = threading.Lock()
        self._publish_seq = 0
        # The command in force, re-sent as the base driver must execute it now.
        self._actuation_lock = threading.Lock()
        self._in_force: Command | None = None
        self._last_actuation_ns = 0
        # The base driver holds each Twist: re-sent as often as the engine's yaw-rate
        # hold assumes (the service checks a ROS 2 base as a yaw-rate actuator).
        self._resend_ns = resend_interval_ns(engine)
        self._lead_ns = round(config.command_lead_s * 1e9)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._setpoint_seq = 0
        self._state_seq = 0
        self._foreign: set[str] = set()
        self._mono: Callable[[], int] = time.monotonic_ns
        self._wall: Callable[[], int] = time.time_ns
        self._counters_lock = threading.Lock()
        self.counters = {
            "setpoints": 0,
            "mapped": 0,
            "rejected": 0,
            "states": 0,
            "rejected_states": 0,
            "oversized": 0,
            "sent": 0,
            "resent": 0,
            "expired_stops": 0,
        }

    # -- Adapter ---------------------------------------------------------------------
    def start(self, port: GatewayPort) -> None:
        """Open the session, announce the node and its endpoints, subscribe, and start
        the re-send thread."""
        if self._thread is not None:
            raise Ros2Error("ros2: adapter already started")
        self._port = port
        session = self._session.open()
        cfg = self.config
        zid = str(session.info.zid())
        qos = ros_wire.Qos(depth=cfg.qos_depth)

        def entity(
            entity_id: int, kind: ros_wire.EntityKind, topic: str | None = None, typename: str = ""
        ) -> ros_wire.Entity:
            endpoint = None
            if topic is not None:
                type_hash = self.types.type_hash(typename) if cfg.type_hashes else None
                endpoint = ros_wire.Endpoint(topic, typename, type_hash, qos)
            return ros_wire.Entity(
                cfg.domain_id,
                zid,
                NODE_ID,
                entity_id,
                kind,
                cfg.node_name,
                namespace=cfg.node_namespace,
                endpoint=endpoint,
            )

        node = entity(NODE_ID, ros_wire.EntityKind.NODE)
        cmd_sub = entity(
            CMD_SUBSCRIPTION_ID, ros_wire.EntityKind.SUBSCRIPTION, cfg.cmd_topic, self.cmd_type
        )
        odom_sub = entity(
            ODOM_SUBSCRIPTION_ID, ros_wire.EntityKind.SUBSCRIPTION, cfg.odom_topic, ODOMETRY
        )
        safe_pub = entity(
            SAFE_PUBLISHER_ID, ros_wire.EntityKind.PUBLISHER, cfg.safe_topic, self.safe_type
        )
        self.tokens = {
            "node": node.token(),
            "cmd": cmd_sub.token(),
            "odom": odom_sub.token(),
            "safe": safe_pub.token(),
        }
        self._gid = safe_pub.gid()
        self._publisher = session.declare_publisher(
            self.keys["safe"],
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            # DROP, as the Zenoh bridge's commands: a stalled subscriber must not stall
            # the decision path; a dropped command is re-sent within T/2.
            congestion_control=zenoh.CongestionControl.DROP,
        )
        liveliness = session.liveliness()
        self._declared += [
            self._publisher,
            session.declare_subscriber(self.keys["cmd"], self._on_cmd),
            session.declare_subscriber(self.keys["odom"], self._on_odom),
            liveliness.declare_subscriber(
                f"{ros_wire.LIVELINESS_PREFIX}/{cfg.domain_id}/*/*/*/MP/*/*/*/"
                f"{ros_wire.mangle(cfg.safe_topic)}/**",
                self._on_safe_publisher_token,
                history=True,
            ),
        ]
        # The tokens last: once `ros2 topic list` shows the gateway, it is listening.
        self._declared += [liveliness.declare_token(token) for token in self.tokens.values()]
        self._thread = threading.Thread(target=self._run, name="roverguard-ros2", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self._declared.clear()
        self._publisher = None
        self._session.close()

    def report(self) -> dict[str, object]:
        with self._counters_lock:
            report: dict[str, object] = dict(self.counters)
        report["foreign_safe_publishers"] = len(self._foreign)
        return report

    def _count(self, *names: str) -> None:
        with self._counters_lock:
            for name in names:
                self.counters[name] += 1

    # -- in --------------------------------------------------------------------------
    def _payload(self, sample: zenoh.Sample) -> bytes | str:
        """The sample's bytes, or why it is refused unread (oversized)."""
        payload = sample.payload
        if len(payload) > MAX_MESSAGE_BYTES:
            self._count("oversized")
            return (
                f"at {sample.key_expr}: payload of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}"
            )
        return payload.to_bytes()

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        port = self._port
        if port is None:
            return
        received_ns = self._wall()
        raw = self._payload(sample)
        if isinstance(raw, str):
            self._count("setpoints", "rejected")
            port.on_malformed_setpoint(raw, transport=self.name)
            return
        try:
            setpoint = self._map(sample, raw, port, received_ns)
        except (Ros2Error, ros_wire.RosWireError) as error:
            self._count("setpoints", "rejected")
            port.on_malformed_setpoint(
                f"{self.config.cmd_topic}: {error}", transport=self.name, raw=raw
            )
            return
        except Exception as error:  # fail closed, counted like the rest
            self._count("setpoints", "rejected")
            port.on_malformed_setpoint(
                f"{self.config.cmd_topic}: internal error mapping: {error!r}",
                transport=self.name,
                raw=raw,
            )
            return
        try:
            port.on_setpoint(setpoint, transport=self.name, raw=raw)
        finally:
            self._count("setpoints", "mapped")

    def _map(
        self, sample: zenoh.Sample, raw: bytes, port: GatewayPort, received_ns: int
    ) -> Setpoint:
        attachment = sample.attachment
        stamp = ros_wire.Attachment.decode(None if attachment is None else attachment.to_bytes())
        message = self.types.decode(raw, self.cmd_type)
        velocity = velocity_of(message, self.cmd_type, self.config.base_frame)
        state = port.latest_state()
        if state is None:
            raise Ros2Error("no odometry yet (the sensed speed is needed)")
        k, a = velocity_setpoint(velocity, state.v, self.params)
        self._setpoint_seq += 1
        try:
            return Setpoint(
                vehicle=self._vehicle,
                seq=self._setpoint_seq,
                stamp_ns=max(0, stamp.timestamp_ns),
                waypoint=port.current_waypoint(),
                k=k,
                a=a,
            )
        except (msgspec.ValidationError, ValueError) as error:
            raise Ros2Error(str(error)) from error

    def _on_odom(self, sample: zenoh.Sample) -> None:
        port = self._port
        if port is None:
            return
        raw = self._payload(sample)
        if isinstance(raw, str):
            self._count("rejected_states")
            port.on_rejected_input("state", raw, transport=self.name)
            return
        try:
            message = self.types.decode(raw, ODOMETRY)
            odom = odometry_state(message, self.config)
            self._state_seq += 1
            state = StateSample(
                vehicle=self._vehicle,
                seq=self._state_seq,
                stamp_err_ns=min(MAX_STAMP_ERR_NS, round(self.config.odom_stamp_err_s * 1e9)),
                **odom._asdict(),  # the pose, speed, their error bounds and the stamp
            )
        except (Ros2Error, ros_wire.RosWireError, msgspec.ValidationError, ValueError) as error:
            self._count("rejected_states")
            port.on_rejected_input(
                "state", f"{self.config.odom_topic}: {error}", transport=self.name, raw=raw
            )
            return
        self._count("states")
        port.on_state(state, transport=self.name)
        self._actuate()

    def _on_safe_publisher_token(self, sample: zenoh.Sample) -> None:
        token = str(sample.key_expr)
        if token == self.tokens.get("safe"):
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._foreign.add(token)
        else:
            self._foreign.discard(token)

    # -- out -------------------------------------------------------------------------
    def send_command(self, command: Command) -> None:
        """The command (accepted or fallback) becomes the one in force and goes out at
        once; re-sent at each odometry sample and at least every ``resend_interval_ns`` (``_actuate``)."""
        with self._actuation_lock:
            self._in_force = command
            self._publish_now(self._mono())
        self._count("sent")

    def _actuate(self) -> None:
        """Re-send the command in force as the base driver must execute it now (a stop
        once it has expired)."""
        with self._actuation_lock:
            if self._in_force is None:
                return
            now = self._mono()
            expired = now >= self._in_force.valid_until_ns
            self._publish_now(now)
        self._count("expired_stops" if expired else "resent")

    def _publish_now(self, now: int) -> None:
        command = self._in_force
        assert command is not None
        linear, angular = executed_velocity(
            command,
            now,
            lead_ns=self._lead_ns,
            period_s=self.params.T,
            speed_cap=self._speed_cap,
        )
        self._publish(linear, angular)
        self._last_actuation_ns = now

    def _publish(self, linear_x: float, angular_z: float) -> None:
        publisher = self._publisher
        if publisher is None:
            return
        types = self.types
        vec = types.store.types["geometry_msgs/msg/Vector3"]
        twist = types.new(TWIST, linear=vec(linear_x, 0.0, 0.0), angular=vec(0.0, 0.0, angular_z))
        wall = self._wall()
        if self.safe_type == TWIST_STAMPED:
            sec, nanosec = divmod(wall, 1_000_000_000)
            header = types.new(
                "std_msgs/msg/Header",
                stamp=types.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec),
                frame_id=self.config.base_frame,
            )
            message = types.new(TWIST_STAMPED, header=header, twist=twist)
        else:
            message = twist
        payload = types.encode(message, self.safe_type)
        with self._publish_lock:
            self._publish_seq += 1
            attachment = ros_wire.Attachment(self._publish_seq, wall, self._gid).encode()
            publisher.put(payload, attachment=attachment)

    def send_decision(self, record: DecisionRecord) -> None:
        """Decisions are not published over ROS 2 (the decision log has them)."""

    def _run(self) -> None:
        """The re-send timer: the command in force at least every ``resend_interval_ns`` when odometry is
        late."""
        while not self._stop.is_set():
            with self._actuation_lock:
                due = self._last_actuation_ns + self._resend_ns if self._in_force else None
            now = self._mono()
            if due is not None and now >= due:
                self._actuate()
                continue
            wait_ns = self._resend_ns if due is None else due - now
            self._stop.wait(max(0.0005, wait_ns / 1e9))

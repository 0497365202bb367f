"""The ROS 2 adapter (adapters/ros2_zenoh.py): the mapping, and a gateway process
guarding /cmd_vel over Zenoh with a Python peer speaking rmw_zenoh's format.

The peer builds its samples from adapters/ros_wire.py, whose bytes, keys, attachment
and tokens tests/test_ros_wire.py checks against upstream values.
"""

from __future__ import annotations

import math
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from commands import make_command
from gatewaytoml import engine_toml
from netutil import client_session, free_port, gateway_argv, wait_for
from roverguard.adapters import ros_wire as rw
from roverguard.adapters.ros2_zenoh import (
    ODOMETRY,
    TWIST,
    TWIST_STAMPED,
    Ros2Error,
    Velocity,
    executed_velocity,
    odometry_state,
    quaternion_yaw_enu,
    velocity_of,
    velocity_setpoint,
)
from roverguard.decisionlog.reading import open_log
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord
from roverguard.schemas.ros2 import Ros2Config

PLAN = Path(__file__).resolve().parent.parent / "sim" / "worlds" / "rect.toml"
PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
TYPES = rw.RosTypes()
T_ = TYPES.store.types


def twist(vx: float, wz: float, vy: float = 0.0):
    vec = T_["geometry_msgs/msg/Vector3"]
    return T_[TWIST](linear=vec(vx, vy, 0.0), angular=vec(0.0, 0.0, wz))


def odometry(east: float, north: float, psi: float, v: float, stamp_ns: int, **kw):
    import numpy as np

    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    header = T_["std_msgs/msg/Header"](
        T_["builtin_interfaces/msg/Time"](sec, nanosec), kw.get("frame", "odom")
    )
    pose = T_["geometry_msgs/msg/Pose"](
        T_["geometry_msgs/msg/Point"](east, north, 0.0),
        T_["geometry_msgs/msg/Quaternion"](0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2)),
    )
    pose_cov = np.zeros(36)
    pose_cov[0], pose_cov[7] = kw.get("var_x", 0.0), kw.get("var_y", 0.0)
    twist_cov = np.zeros(36)
    twist_cov[0] = kw.get("var_v", 0.0)
    return T_[ODOMETRY](
        header=header,
        child_frame_id=kw.get("child", "base_link"),
        pose=T_["geometry_msgs/msg/PoseWithCovariance"](pose, pose_cov),
        twist=T_["geometry_msgs/msg/TwistWithCovariance"](twist(v, 0.0), twist_cov),
    )


# -- mapping ---------------------------------------------------------------------------
def test_velocity_maps_to_curvature_and_acceleration() -> None:
    k, a = velocity_setpoint(Velocity(2.0, 0.0, 0.5), 1.8, PARAMS)
    assert k == pytest.approx(0.25) and a == pytest.approx(2.0)
    k, a = velocity_setpoint(Velocity(5.0, 0.0, -1.0), 1.0, PARAMS)  # right turn, clamped
    assert k == pytest.approx(-0.2) and a == PARAMS.A
    assert velocity_setpoint(Velocity(0.0, 0.0, 0.0), 1.0, PARAMS) == (0.0, -PARAMS.B)


@pytest.mark.parametrize(
    ("velocity", "match"),
    [
        (Velocity(0.0, 0.0, 0.4), "turning in place"),
        (Velocity(-0.3, 0.0, 0.0), "reverse"),
        (Velocity(1.0, 0.2, 0.0), "lateral velocity linear.y"),
        (Velocity(math.nan, 0.0, 0.0), "`linear_x` must be finite"),
        (Velocity(1.0, 0.0, math.inf), "`angular_z` must be finite"),
    ],
)
def test_unrepresentable_velocities_are_rejected(velocity: Velocity, match: str) -> None:
    with pytest.raises(Ros2Error, match=match):
        velocity_setpoint(velocity, 1.0, PARAMS)


def test_twist_stamped_frame_is_checked() -> None:
    header = T_["std_msgs/msg/Header"](T_["builtin_interfaces/msg/Time"](1, 0), "map")
    stamped = T_[TWIST_STAMPED](header=header, twist=twist(1.0, 0.1))
    with pytest.raises(Ros2Error, match="frame_id 'map'"):
        velocity_of(stamped, TWIST_STAMPED, "base_link")
    header = T_["std_msgs/msg/Header"](T_["builtin_interfaces/msg/Time"](1, 0), "base_link")
    ok = T_[TWIST_STAMPED](header=header, twist=twist(1.0, 0.1))
    assert velocity_of(ok, TWIST_STAMPED, "base_link") == Velocity(1.0, 0.0, 0.1)


def test_odometry_maps_to_enu_state() -> None:
    config = Ros2Config(pos_err_m=0.05, covariance_sigmas=3.0)
    state = odometry_state(
        odometry(
            3.0, -4.0, 2.5, 1.2, 1_700_000_000_500_000_000, var_x=0.01, var_y=0.04, var_v=0.0001
        ),
        config,
    )
    assert (state.east, state.north, state.v) == (3.0, -4.0, 1.2)
    assert state.psi == pytest.approx(2.5)
    assert state.pos_err == pytest.approx(3 * 0.2) and state.v_err == pytest.approx(0.03)
    assert state.stamp_ns == 1_700_000_000_500_000_000
    # A small backward speed reads as 0 with that much speed error; a larger is refused.
    slow = odometry_state(odometry(0, 0, 0, -0.02, 10**18), Ros2Config())
    assert slow.v == 0.0 and slow.v_err == pytest.approx(0.02)
    with pytest.raises(Ros2Error, match="moving backwards"):
        odometry_state(odometry(0, 0, 0, -0.5, 10**18), Ros2Config())
    with pytest.raises(Ros2Error, match="frame_id 'map'"):
        odometry_state(odometry(0, 0, 0, 1.0, 10**18, frame="map"), Ros2Config())
    with pytest.raises(Ros2Error, match="child_frame_id 'odom'"):
        odometry_state(odometry(0, 0, 0, 1.0, 10**18, child="odom"), Ros2Config())
    with pytest.raises(Ros2Error, match="not a time"):
        odometry_state(odometry(0, 0, 0, 1.0, 0), Ros2Config())
    with pytest.raises(Ros2Error, match="unknown or invalid"):
        odometry_state(odometry(0, 0, 0, 1.0, 10**18, var_x=-1.0), Ros2Config(covariance_sigmas=2))


def test_quaternion_yaw_is_counter_clockwise_from_x() -> None:
    for psi in (0.0, 0.3, math.pi / 2, -2.0, 3.0):
        assert quaternion_yaw_enu(0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2)) == pytest.approx(
            psi
        )
    with pytest.raises(Ros2Error, match="not a unit quaternion"):
        quaternion_yaw_enu(0.0, 0.0, 0.0, 0.0)


def command(k: float, a: float, v_basis: float, decided: int = 10**9, source: str = "accepted"):
    return make_command(
        source=source,  # type: ignore[arg-type]
        vehicle="r", reason="", waypoint="w", k=k, a=a,
        v_target=max(0.0, v_basis + a * PARAMS.T), v_basis=v_basis, decided_ns=decided,
        valid_until_ns=decided + 100_000_000, valid_until_wall_ns=decided + 100_000_000,
    )  # fmt: skip


def test_executed_velocity_follows_the_profile_at_the_checked_curvature() -> None:
    cmd = command(k=0.5, a=-1.5, v_basis=2.0)
    linear, angular = executed_velocity(
        cmd, 10**9 + 40_000_000, lead_ns=10_000_000, period_s=0.1, speed_cap=0.0
    )
    assert linear == pytest.approx(2.0 - 1.5 * 0.05) and angular == pytest.approx(0.5 * linear)
    # Mapped back, the published Twist is the checked curvature.
    assert velocity_setpoint(Velocity(linear, 0.0, angular), linear, PARAMS)[0] == pytest.approx(
        0.5
    )
    assert executed_velocity(cmd, 10**9 + 40_000_000, lead_ns=0, period_s=0.1, speed_cap=1.0) == (
        1.0,
        0.5,
    )
    assert executed_velocity(cmd, 10**9 + 100_000_000, lead_ns=0, period_s=0.1, speed_cap=0.0) == (
        0.0,
        0.0,
    )
    stopped = command(k=-0.3, a=-1.5, v_basis=0.0)
    assert executed_velocity(stopped, 10**9, lead_ns=0, period_s=0.1, speed_cap=0.0) == (0.0, 0.0)


def test_config_rejects_bad_topics() -> None:
    import msgspec

    with pytest.raises(msgspec.ValidationError, match="cmd_topic"):
        msgspec.convert({"cmd_topic": "cmd_vel"}, Ros2Config)
    with pytest.raises(msgspec.ValidationError, match="must differ"):
        msgspec.convert({"safe_topic": "/cmd_vel"}, Ros2Config)


# -- end to end: a gateway process and an rmw_zenoh-format peer --------------------------
def write_config(tmp_path: Path, port: int) -> Path:
    config = tmp_path / "gateway.toml"
    config.write_text(
        f"""
plan = "{PLAN}"
status_interval_s = 0.5
{engine_toml()}[log]
directory = "{tmp_path / "logs"}"
process = false
[ros2]
[ros2.zenoh]
mode = "peer"
connect = []
listen = ["tcp/127.0.0.1:{port}"]
"""
    )
    return config


class RosPeer:
    """A ROS 2 robot as rmw_zenoh puts it on the wire: a plant that drives what comes on
    /cmd_vel_safe and publishes /odom, and a controller publishing /cmd_vel."""

    def __init__(self, port: int) -> None:
        self.session = client_session(port)
        zid = str(self.session.info.zid())
        self.keys = {
            name: rw.topic_key(0, topic, typename, TYPES.type_hash(typename))
            for name, topic, typename in (
                ("cmd", "/cmd_vel", TWIST),
                ("odom", "/odom", ODOMETRY),
                ("safe", "/cmd_vel_safe", TWIST),
            )
        }
        self.gids = {}
        for name, entity_id, topic, typename in (
            ("cmd", 1, "/cmd_vel", TWIST),
            ("odom", 2, "/odom", ODOMETRY),
        ):
            entity = rw.Entity(
                0,
                zid,
                0,
                entity_id,
                rw.EntityKind.PUBLISHER,
                "peer",
                endpoint=rw.Endpoint(topic, typename, TYPES.type_hash(typename)),
            )
            self.gids[name] = entity.gid()
        self.pubs = {
            name: self.session.declare_publisher(self.keys[name]) for name in ("cmd", "odom")
        }
        self.seq = {"cmd": 0, "odom": 0}
        self.lock = threading.Lock()
        self.safe: list[tuple[float, float, rw.Attachment]] = []  # (linear.x, angular.z, att)
        self.sub = self.session.declare_subscriber(self.keys["safe"], self._on_safe)
        # The plant: starts at sw_out heading east at 2 m/s, drives the safe command.
        self.east, self.north, self.psi, self.v = 30.0, 0.0, 0.0, 2.0
        self.drive = (2.0, 0.0)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._plant, daemon=True)

    def put(self, name: str, payload: bytes) -> None:
        self.seq[name] += 1
        att = rw.Attachment(self.seq[name], time.time_ns(), self.gids[name]).encode()
        self.pubs[name].put(payload, attachment=att)

    def _on_safe(self, sample: zenoh.Sample) -> None:
        msg = TYPES.decode(sample.payload.to_bytes(), TWIST)
        att = rw.Attachment.decode(sample.attachment.to_bytes())  # type: ignore[union-attr]
        with self.lock:
            self.safe.append((msg.linear.x, msg.angular.z, att))
            self.drive = (msg.linear.x, msg.angular.z)

    def odom(self) -> None:
        self.put(
            "odom",
            TYPES.encode(
                odometry(self.east, self.north, self.psi, self.v, time.time_ns()), ODOMETRY
            ),
        )

    def _plant(self) -> None:
        dt = 0.02
        while not self.stop.wait(dt):
            with self.lock:
                self.v, rate = self.drive
            self.psi += rate * dt
            self.east += self.v * math.cos(self.psi) * dt
            self.north += self.v * math.sin(self.psi) * dt
            self.odom()

    def cmd(self, vx: float, wz: float) -> None:
        self.put("cmd", TYPES.encode(twist(vx, wz), TWIST))

    def outputs(self) -> list[tuple[float, float, rw.Attachment]]:
        with self.lock:
            return list(self.safe)

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=2)
        self.session.close()


@pytest.mark.network
def test_gateway_guards_cmd_vel_over_rmw_zenoh(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        gateway_argv(write_config(tmp_path, port)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    peer = None
    try:
        # The gateway is up when its liveliness tokens are (it declares them last).
        def tokens() -> list[str]:
            nonlocal peer
            if peer is None:
                try:
                    peer = RosPeer(port)
                except zenoh.ZError:
                    return []
            return [
                str(r.ok.key_expr) for r in peer.session.liveliness().get("@ros2_lv/0/**") if r.ok
            ]

        assert wait_for(lambda: len(tokens()) >= 4, timeout=20), proc.poll()
        assert peer is not None
        parsed = {(t.kind, t.topic) for t in map(rw.parse_token, tokens())}
        assert parsed == {
            (rw.EntityKind.NODE, None),
            (rw.EntityKind.SUBSCRIPTION, "/cmd_vel"),
            (rw.EntityKind.SUBSCRIPTION, "/odom"),
            (rw.EntityKind.PUBLISHER, "/cmd_vel_safe"),
        }
        publisher_token = next(t for t in tokens() if "/MP/" in t)
        assert rw.parse_token(publisher_token).type_hash == TYPES.type_hash(TWIST)
        assert rw.parse_token(publisher_token).node_name == "roverguard"

        peer.thread.start()

        # Safe: hold 2 m/s along the plan's first line at 20 Hz; the gateway's answers
        # bring the plant (which drives only what comes on /cmd_vel_safe) up to it.
        def at_speed() -> bool:
            peer.cmd(2.0, 0.0)
            time.sleep(0.05)
            return any(lx > 1.98 for lx, _, _ in peer.outputs()[-3:])

        assert wait_for(at_speed, timeout=15, interval=0.0)
        for _ in range(10):
            peer.cmd(2.0, 0.0)
            time.sleep(0.05)
        tail = peer.outputs()[-10:]
        assert all(lx == pytest.approx(2.0, abs=0.05) and az == 0.0 for lx, az, _ in tail), tail
        # Unsafe: a 1 m radius turn off the path (k = 1), 20 Hz for 0.6 s.
        before = len(peer.outputs())
        for _ in range(12):
            peer.cmd(2.0, 2.0)
            time.sleep(0.05)
        unsafe = peer.outputs()[before:]
        assert unsafe, "no command during the unsafe phase"
        # Nothing published steers the unsafe curvature; the speed falls (braking).
        assert all(abs(az) <= 0.5 * max(lx, 1e-9) for lx, az, _ in unsafe), unsafe
        assert unsafe[-1][0] < 2.0 - 1.5 * 0.3, unsafe[-1]
        # Turning in place is refused too.
        peer.cmd(0.0, 1.0)
        # Every sample carries rmw_zenoh's attachment: the MP token's GID, seq counting up.
        outputs = peer.outputs()
        assert {att.gid for _, _, att in outputs} == {rw.gid_of(publisher_token)}
        seqs = [att.sequence for _, _, att in outputs]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    finally:
        if peer is not None:
            peer.close()
        proc.terminate()
        try:
            _, stderr = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise
    assert proc.returncode == 0, stderr.decode()[-2000:]
    records = [
        e.envelope.record
        for e in open_log(next((tmp_path / "logs").glob("*.mcap")), {"/decision": DecisionRecord})
        if e.kind == "/decision"
    ]
    ros = [r for r in records if r.setpoint is not None or r.setpoint_error is not None]
    accepted = [r for r in ros if r.command is not None and r.command.source == "accepted"]
    assert accepted and all(r.setpoint.k == 0.0 for r in accepted)
    assert any(r.setpoint is not None and r.setpoint.k == pytest.approx(1.0) for r in ros)
    assert not any(
        r.command.source == "accepted" and r.setpoint is not None and r.setpoint.k != 0.0
        for r in ros
        if r.command is not None
    )
    assert any(r.setpoint_error and "turning in place" in r.setpoint_error for r in ros)


# -- access rules: deploy/zenoh/ros2-acl.json5 on a router ----------------------------------
ROS2_ACL = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "ros2-acl.json5"


@pytest.mark.network
def test_ros2_acl_keeps_other_nodes_off_cmd_vel_safe(tmp_path: Path) -> None:
    import os

    from roverguard.adapters.zenoh_security import build_config, router_config
    from roverguard.schemas.zenoh import ZenohConfig
    from test_zenoh_security import Topology, assert_denied, deliver

    names = ("gateway", "base_driver", "ros_node")
    passwords = {n: os.urandom(6).hex() for n in names}
    files = {}
    for name in names:
        files[name] = tmp_path / f"{name}.usrpwd"
        files[name].write_text(f"{name}:{passwords[name]}\n")
        files[name].chmod(0o600)
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("".join(f"{n}:{p}\n" for n, p in passwords.items()))
    dictionary.chmod(0o600)
    safe = rw.topic_key(0, "/cmd_vel_safe", TWIST, TYPES.type_hash(TWIST))
    odom = rw.topic_key(0, "/odom", ODOMETRY, TYPES.type_hash(ODOMETRY))
    cmd = rw.topic_key(0, "/cmd_vel", TWIST, TYPES.type_hash(TWIST))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    top = Topology()
    try:
        top.open(
            router_config(
                listen=[endpoint], access_control_file=ROS2_ACL, dictionary_file=dictionary
            )
        )

        def client(name: str) -> zenoh.Session:
            conf = ZenohConfig(mode="client", connect=[endpoint], usrpwd_file=str(files[name]))
            return top.open(build_config(conf))

        gateway, base, nav2, listener = (client(n) for n in (*names, "ros_node"))
        at_base = top.subscribe(base, safe)
        at_listener = top.subscribe(listener, safe)  # another node that echoes the topic
        odom_at_gateway = top.subscribe(gateway, odom)
        cmd_at_gateway = top.subscribe(gateway, cmd)
        # Positive controls: the gateway drives the base; the base's odometry and Nav2's
        # commands reach the gateway.
        assert deliver(gateway, safe, at_base, "gateway")
        assert deliver(base, odom, odom_at_gateway, "odom")
        assert deliver(nav2, cmd, cmd_at_gateway, "nav2")
        # Nav2 (any ros_node) cannot reach the base on cmd_vel_safe, nor forge odometry;
        # the base driver cannot put on cmd_vel_safe either (seen by another node).
        assert_denied(lambda p: nav2.put(safe, p), lambda m: gateway.put(safe, m), at_base)
        assert_denied(lambda p: base.put(safe, p), lambda m: gateway.put(safe, m), at_listener)
        assert_denied(lambda p: nav2.put(odom, p), lambda m: base.put(odom, m), odom_at_gateway)
        # The graph still works for everyone: liveliness tokens cross the router.
        token = nav2.liveliness().declare_token("@ros2_lv/0/abc/0/0/NN/%/%/nav2")
        assert wait_for(
            lambda: any(r.ok for r in gateway.liveliness().get("@ros2_lv/0/**")), timeout=5
        )
        token.undeclare()
    finally:
        top.close()


# -- the adapter in-process: a fake gateway port, TwistStamped in and out -----------------
class FakePort:
    """The gateway side of adapters.base.GatewayPort, recording what the adapter hands it."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.setpoints: list = []
        self.malformed: list[str] = []
        self.states: list = []
        self.rejected: list[str] = []

    def on_setpoint(self, setpoint, *, transport, raw=None) -> None:
        with self.lock:
            self.setpoints.append(setpoint)

    def on_malformed_setpoint(self, error, *, transport, raw=None) -> None:
        with self.lock:
            self.malformed.append(error)

    def on_state(self, sample, *, transport) -> None:
        with self.lock:
            self.states.append(sample)

    def on_rejected_input(self, channel, error, *, transport, raw=None) -> None:
        with self.lock:
            self.rejected.append(error)

    def latest_state(self):
        with self.lock:
            return self.states[-1] if self.states else None

    def current_waypoint(self) -> str:
        return "s_mid"

    def status(self):  # pragma: no cover - not used by this adapter
        raise NotImplementedError


def stamped(vx: float, wz: float, frame: str = "base_link"):
    header = T_["std_msgs/msg/Header"](T_["builtin_interfaces/msg/Time"](5, 0), frame)
    return T_[TWIST_STAMPED](header=header, twist=twist(vx, wz))


@pytest.mark.network
def test_adapter_maps_stamped_commands_and_resends_the_command_in_force() -> None:
    from roverguard.adapters.ros2_zenoh import Ros2Bridge
    from roverguard.schemas.config import EngineConfig
    from roverguard.schemas.zenoh import ZenohConfig

    port_no = free_port()
    config = Ros2Config(
        zenoh=ZenohConfig(mode="peer", listen=[f"tcp/127.0.0.1:{port_no}"]),
        cmd_type="twist_stamped",
        safe_type="twist_stamped",
    )
    bridge = Ros2Bridge(config, EngineConfig(vehicle="rover1", params=PARAMS))
    port = FakePort()
    bridge.start(port)  # type: ignore[arg-type]
    peer = client_session(port_no)
    outputs: list = []
    lock = threading.Lock()

    def on_safe(sample: zenoh.Sample) -> None:
        with lock:
            outputs.append(TYPES.decode(sample.payload.to_bytes(), TWIST_STAMPED))

    try:
        keys = bridge.keys
        assert keys["cmd"].endswith(
            "geometry_msgs::msg::dds_::TwistStamped_/RIHS01_" + UPSTREAM_TWIST_STAMPED
        )
        sub = peer.declare_subscriber(keys["safe"], on_safe)
        gid = bytes(16)
        odom_pub, cmd_pub = (
            peer.declare_publisher(keys["odom"]),
            peer.declare_publisher(keys["cmd"]),
        )

        def put(pub, payload: bytes, seq: int, stamp_ns: int | None = None) -> None:
            pub.put(
                payload, attachment=rw.Attachment(seq, stamp_ns or time.time_ns(), gid).encode()
            )

        # State: odometry becomes a StateSample in the plan's ENU frame.
        stamp = time.time_ns()
        assert wait_for(
            lambda: (
                put(odom_pub, TYPES.encode(odometry(31.0, 0.5, 0.1, 1.5, stamp), ODOMETRY), 1),
                bool(port.states),
            )[1]
        )
        state = port.states[0]
        assert (state.east, state.north, state.v, state.stamp_ns) == (31.0, 0.5, 1.5, stamp)
        assert state.psi == pytest.approx(0.1)
        # A stamped command: (k, a) from it, stamped with the attachment's time.
        put(cmd_pub, TYPES.encode(stamped(2.0, 0.5), TWIST_STAMPED), 2, stamp_ns=123_456_789)
        assert wait_for(lambda: bool(port.setpoints))
        sp = port.setpoints[0]
        assert (sp.k, sp.waypoint, sp.stamp_ns) == (pytest.approx(0.25), "s_mid", 123_456_789)
        assert sp.a == pytest.approx(min(PARAMS.A, (2.0 - 1.5) / PARAMS.T))
        # Refused: no attachment, the wrong frame, an undecodable payload.
        cmd_pub.put(TYPES.encode(stamped(2.0, 0.5), TWIST_STAMPED))
        put(cmd_pub, TYPES.encode(stamped(2.0, 0.5, frame="map"), TWIST_STAMPED), 3)
        put(cmd_pub, b"\x00\x01\x00\x00\x01", 4)
        assert wait_for(lambda: len(port.malformed) >= 3)
        assert any("attachment: missing" in m for m in port.malformed)
        assert any("frame_id 'map'" in m for m in port.malformed)
        assert any("does not decode" in m for m in port.malformed)
        # The command in force: re-sent (no odometry comes now) with angular/linear = k,
        # then stops once it expires.
        now = time.monotonic_ns()
        cmd = make_command(
            vehicle="rover1", source="fallback", waypoint="s_mid", k=0.5, a=-1.0, v_target=1.8,
            v_basis=2.0, decided_ns=now, valid_until_ns=now + 300_000_000,
            valid_until_wall_ns=time.time_ns() + 300_000_000,
        )  # fmt: skip
        bridge.send_command(cmd)
        assert wait_for(lambda: bridge.report()["expired_stops"] >= 2, timeout=10)
        with lock:
            got = list(outputs)
        moving = [m for m in got if m.twist.linear.x > 0.0]
        assert len(moving) >= 2 and bridge.report()["resent"] >= 1
        assert all(m.twist.angular.z == pytest.approx(0.5 * m.twist.linear.x) for m in moving)
        assert all(m.header.frame_id == "base_link" for m in got)
        assert got[-1].twist.linear.x == 0.0 and got[-1].twist.angular.z == 0.0
        # Another publisher announcing /cmd_vel_safe is counted.
        token = peer.liveliness().declare_token(
            "@ros2_lv/0/abcdef/0/7/MP/%/%/rogue/%cmd_vel_safe/"
            "geometry_msgs::msg::dds_::TwistStamped_/RIHS01_"
            + UPSTREAM_TWIST_STAMPED
            + "/::,:,:,:,,"
        )
        assert wait_for(lambda: bridge.report()["foreign_safe_publishers"] == 1)
        token.undeclare()
        assert wait_for(lambda: bridge.report()["foreign_safe_publishers"] == 0)
        sub.undeclare()
    finally:
        bridge.close()
        peer.close()


UPSTREAM_TWIST_STAMPED = "5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"


def test_a_bad_ros2_section_is_a_config_error(tmp_path: Path) -> None:
    from roverguard.gateway.service import ConfigError, build

    config = write_config(tmp_path, free_port())
    config.write_text(config.read_text().replace("[ros2]\n", '[ros2]\ncmd_topic = "cmd_vel"\n'))
    with pytest.raises(ConfigError, match=r"ros2\.cmd_topic"):
        build(config)

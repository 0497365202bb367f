"""PX4's Zenoh link (adapters/px4_zenoh.py): keys and payloads byte for byte against the
upstream definitions, the state and clock mappings, and the gateway driving the PX4
rover emulator (sim/px4_zenoh_vehicle.py) on loopback (free ports, scouting off; every
session a test opens is closed by it)."""

from __future__ import annotations

import math
import random
import struct
import time
from pathlib import Path
from types import SimpleNamespace

import msgspec
import pytest
from arcstream import ArcStream
from commands import make_command
from gatewaytoml import px4_gateway_config
from mcaputil import logged_decisions
from netutil import free_port, wait_for
from roverguard.adapters.mavlink_mapping import MavlinkError
from roverguard.adapters.px4_zenoh import (
    ATTITUDE_SETPOINT,
    OFFBOARD_CONTROL_MODE,
    RATE_SETPOINT,
    SPEED_SETPOINT,
    VEHICLE_ODOMETRY,
    OneWayClock,
    Px4Wire,
    Px4ZenohAdapter,
    state_from_vehicle_odometry,
)
from roverguard.adapters.ros_wire import RosTypes
from roverguard.adapters.zenoh_security import router_config
from roverguard.gateway.service import ConfigError, build, load_config
from roverguard.schemas.px4_zenoh import Px4ZenohConfig
from roverguard.sim.px4_zenoh_vehicle import Px4RoverParams, Px4ZenohVehicle, params_section
from test_zenoh_security import Topology, assert_denied, client, deliver, secrets  # noqa: F401

HEADER = b"\x00\x01\x00\x00"
# Type hashes of PX4's own build, as an independent Zenoh program (a Julia PX4
# offboard example) has them in its keys: PX4-Autopilot's OffboardControlMode and
# VehicleOdometry. Ours are computed from the shipped .msg files; they must agree.
UPSTREAM_HASHES = {
    OFFBOARD_CONTROL_MODE: "RIHS01_e87463f252f320d2f197d1feadd643b8645e5ef53a2b158dccfdf11372e00f9f",
    VEHICLE_ODOMETRY: "RIHS01_4295b96ad312084aa35c84bdcec65ba2f57eb4f6a293d57d52d95acbe99ff817",
}
# The surface-vehicle setpoints' fields as PX4-Autopilot's msg/*.msg state them
# (no independent hash found): the shipped files must define exactly these.
UPSTREAM_FIELDS = {
    SPEED_SETPOINT: "uint64 timestamp\nfloat32 speed_body_x\nfloat32 speed_body_y\n",
    RATE_SETPOINT: "uint64 timestamp\nfloat32 yaw_rate_setpoint\n",
    ATTITUDE_SETPOINT: "uint64 timestamp\nfloat32 yaw_setpoint\n",
}


@pytest.fixture(scope="module")
def wire() -> Px4Wire:
    return Px4Wire(Px4ZenohConfig())


# -- keys and payloads -------------------------------------------------------------------
def test_keys_follow_px4s_format(wire: Px4Wire) -> None:
    """``<domain><topic>/px4_msgs::msg::dds_::<Type>_/RIHS01_<hash>`` (zenoh.cpp),
    inputs under the private prefix, odometry under PX4's /fmu/out."""
    assert wire.keys[OFFBOARD_CONTROL_MODE] == (
        "0/rg/fmu/in/offboard_control_mode/px4_msgs::msg::dds_::OffboardControlMode_/"
        + UPSTREAM_HASHES[OFFBOARD_CONTROL_MODE]
    )
    assert wire.keys[VEHICLE_ODOMETRY] == (
        "0/fmu/out/vehicle_odometry/px4_msgs::msg::dds_::VehicleOdometry_/"
        + UPSTREAM_HASHES[VEHICLE_ODOMETRY]
    )
    assert wire.keys[SPEED_SETPOINT].startswith(
        "0/rg/fmu/in/surface_vehicle_speed_setpoint/px4_msgs::msg::dds_::SurfaceVehicleSpeedSetpoint_/RIHS01_"
    )
    assert wire.keys[RATE_SETPOINT].startswith(
        "0/rg/fmu/in/surface_vehicle_rate_setpoint/px4_msgs::msg::dds_::SurfaceVehicleRateSetpoint_/RIHS01_"
    )
    plain = Px4Wire(Px4ZenohConfig(domain_id=3, input_prefix="/fmu/in", type_hash=False))
    assert plain.keys[SPEED_SETPOINT] == (
        "3/fmu/in/surface_vehicle_speed_setpoint/"
        "px4_msgs::msg::dds_::SurfaceVehicleSpeedSetpoint_/TypeHashNotSupported"
    )


def test_hashes_are_computed_from_the_shipped_definitions(wire: Px4Wire) -> None:
    for typename, expected in UPSTREAM_HASHES.items():
        assert wire.types.type_hash(typename) == expected
    for typename, fields in UPSTREAM_FIELDS.items():
        reference = RosTypes(include_bundled=False)
        from rosbags.typesys import get_types_from_msg

        reference.store.register(get_types_from_msg(fields, typename))
        assert wire.types.type_hash(typename) == reference.type_hash(typename), typename


def test_payloads_match_the_cdr_layouts(wire: Px4Wire) -> None:
    """Hand-packed little-endian CDR after the 4-byte header, fields in .msg order."""
    ocm = wire.offboard_control_mode(123)
    assert ocm == HEADER + struct.pack("<Q7?", 123, False, True, False, False, False, False, False)
    assert len(ocm) == 19
    speed = wire.speed_setpoint(1.5, 7)
    assert speed[:16] == HEADER + struct.pack("<Qf", 7, 1.5)
    assert len(speed) == 20 and math.isnan(struct.unpack("<f", speed[16:])[0])
    rate = wire.rate_setpoint(-0.25, 9)
    assert rate == HEADER + struct.pack("<Qf", 9, -0.25) and len(rate) == 16
    attitude = wire.attitude_setpoint()
    assert len(attitude) == 16 and math.isnan(struct.unpack("<f", attitude[12:])[0])


def odometry_bytes(
    *,
    timestamp: int = 2_000_000,
    sample: int = 1_990_000,
    pose_frame: int = 1,
    position: tuple[float, float, float] = (3.0, 4.0, 0.0),
    yaw: float = 0.0,
    velocity_frame: int = 1,
    velocity: tuple[float, float, float] = (1.0, 0.0, 0.0),
    trailing: bytes = b"",
) -> bytes:
    """VehicleOdometry as PX4 sends it: alignment padding after each uint8 before the
    float arrays (XCDR1 aligns a float32 to 4)."""
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    body = struct.pack(
        "<QQB3x3f4fB3x3f3f3f3f3fBb",
        timestamp,
        sample,
        pose_frame,
        *position,
        *q,
        velocity_frame,
        *velocity,
        0.0,
        0.0,
        0.1,
        *(0.01,) * 9,
        2,
        -1,
    )
    return HEADER + body + trailing


def test_vehicle_odometry_decodes_from_its_layout(wire: Px4Wire) -> None:
    raw = odometry_bytes(trailing=b"\x00" * 8)  # PX4 may pad: trailing bytes are ignored
    assert len(raw) == 118 + 8
    odometry = wire.decode_odometry(raw)
    assert (odometry.timestamp, odometry.timestamp_sample) == (2_000_000, 1_990_000)
    assert list(odometry.position) == [3.0, 4.0, 0.0]
    assert odometry.angular_velocity[2] == pytest.approx(0.1)
    assert (odometry.reset_counter, odometry.quality) == (2, -1)
    again = wire.types.encode(odometry, VEHICLE_ODOMETRY)
    assert again == raw[:118]


def test_state_from_vehicle_odometry(wire: Px4Wire) -> None:
    """NED north 3, east 4, facing east (yaw pi/2), 2 m/s north-east in NED: ENU (4, 3),
    psi 0, the forward speed the projection on the heading."""
    odometry = wire.decode_odometry(odometry_bytes(yaw=math.pi / 2, velocity=(1.0, 2.0, 0.0)))
    pose, v = state_from_vehicle_odometry(odometry)
    assert (pose.east, pose.north) == (4.0, 3.0)
    assert pose.psi == pytest.approx(0.0, abs=1e-7)
    assert v == pytest.approx(2.0, abs=1e-6)
    body = wire.decode_odometry(odometry_bytes(velocity_frame=3, velocity=(1.25, 9.0, 0.0)))
    assert state_from_vehicle_odometry(body)[1] == 1.25
    for bad in (
        odometry_bytes(pose_frame=0),
        odometry_bytes(pose_frame=1, velocity_frame=2),
        odometry_bytes(position=(math.nan, 0.0, 0.0)),
    ):
        with pytest.raises(MavlinkError):
            state_from_vehicle_odometry(wire.decode_odometry(bad))


def test_one_way_clock_is_sound_under_its_latency_bound() -> None:
    """Random delays, the quickest within the bound: every mapped time is within its
    error of the truth; PX4's clock running backwards starts over."""
    rng = random.Random(4)
    bound_ns = 5_000_000
    clock = OneWayClock(drift_ppm=200.0, latency_bound_ns=bound_ns)
    offset = 1_000_000_000_000  # gateway mono - PX4 boot, ns
    for i in range(2000):
        sent = 10_000_000 + i * 20_000_000
        delay = rng.uniform(0.0, bound_ns) if i % 50 == 0 else rng.expovariate(1 / 8e6)
        received = sent + offset + round(delay)
        clock.observe(sent, received)
        measured = sent - 3_000_000
        mapped = clock.to_mono(measured, received)
        assert mapped is not None
        mono, error = mapped
        assert abs(mono - (measured + offset)) <= error, (i, mono - measured - offset, error)
    clock.observe(5_000, 2 * offset)  # a reboot
    assert clock.resets == 1
    assert clock.to_mono(5_000, 2 * offset) is not None


def test_px4_zenoh_config_checks() -> None:
    with pytest.raises(msgspec.ValidationError, match="stream_hz"):
        msgspec.convert({"stream_hz": 10}, Px4ZenohConfig)
    with pytest.raises(msgspec.ValidationError, match="input_prefix"):
        msgspec.convert({"input_prefix": "fmu/in"}, Px4ZenohConfig)


# -- the gateway driving the PX4 emulator ------------------------------------------------
EMULATED_ROVER = Px4RoverParams(
    RO_SPEED_LIM=5.0, RO_ACCEL_LIM=3.5, RO_DECEL_LIM=1.5, COM_OF_LOSS_T=0.5
)
"""The emulator's parameters in the drive test; the gateway is told the same."""
PX4_PARAMS = params_section(EMULATED_ROVER.stated())


def write_config(tmp_path: Path, controller_port: int, px4_port: int) -> Path:
    return px4_gateway_config(tmp_path, controller_port, px4_port, PX4_PARAMS)


def test_px4_zenoh_section_needs_a_controller_side(tmp_path: Path) -> None:
    path = write_config(tmp_path, free_port(), free_port())
    text = path.read_text().replace("[zenoh]\n", "[zenoh]\nenabled = false\n")
    path.write_text(text)
    with pytest.raises(ConfigError, match="px4_zenoh"):
        load_config(path)


@pytest.mark.network
def test_gateway_drives_the_px4_emulator_over_zenoh(tmp_path: Path) -> None:
    """Controller (roverguard keys) -> gateway -> PX4 emulator (PX4's keys): a straight
    setpoint stream drives it; a gentle turn is driven at the checked curvature; a turn
    too tight is replaced by the fallback; when the controller stops the rover brakes
    to 0; when the gateway stops, PX4's offboard loss puts it in Hold."""
    controller_port, px4_port = free_port(), free_port()
    vehicle = Px4ZenohVehicle(
        listen=[f"tcp/127.0.0.1:{px4_port}"],
        rover=EMULATED_ROVER,
        sensed_key="sim/rover1/sensed",
    ).start()
    service = build(write_config(tmp_path, controller_port, px4_port))
    controller: ArcStream | None = None
    try:
        service.start()
        adapter = next(a for a in service.adapters if isinstance(a, Px4ZenohAdapter))
        assert wait_for(lambda: service.gateway.latest_state() is not None, timeout=10.0)
        controller = ArcStream(service, controller_port, lambda: vehicle.snapshot()[1], 2.0)
        assert wait_for(lambda: vehicle.snapshot()[1] > 1.5, timeout=15.0), vehicle.snapshot()
        assert vehicle.mode == "offboard"
        # The stream reaches PX4 at >= 30 Hz (stream_hz 50): count over one second.
        now = time.monotonic_ns()
        recent = [t for t in list(vehicle.speed_setpoint_times) if now - t <= 1_000_000_000]
        assert len(recent) >= 30, len(recent)
        # On the arc (k = 0.025 1/m, r = 40 m) the rover turns at k v: the curvature
        # driven is the one checked.
        with vehicle._lock:
            _, _, v, rate_ccw = vehicle.trace[-1]
        assert rate_ccw / v == pytest.approx(0.025, rel=0.1), (v, rate_ccw)
        # Too tight a turn (|k| eps > 1): replaced by the fallback.
        controller.tight = 3.0
        assert wait_for(lambda: service.gateway.status().rejected_setpoints >= 5, timeout=5.0)
        # Silence from the controller: the watchdog's fallback brakes the rover to 0.
        controller.stop()
        assert wait_for(lambda: vehicle.snapshot()[1] == 0.0, timeout=10.0), vehicle.snapshot()
        assert adapter.command_state() in ("in_force", "expired")
        report = adapter.report()
        assert report["states"] > 50 and report["rejected"] == 0, report
    finally:
        if controller is not None:
            controller.close()
        service.close()
    # The gateway is gone: PX4 loses the offboard signal and holds.
    assert wait_for(lambda: vehicle.mode == "hold", timeout=5.0)
    vehicle.close()
    decisions = logged_decisions(sorted((tmp_path / "logs").glob("*.mcap")))
    assert any(d.outcome == "accepted" for d in decisions)
    assert any(d.outcome == "rejected" and "monitor" in d.reasons for d in decisions)


def test_adapter_sends_the_profile_and_stops_after_expiry() -> None:
    """The stream's setpoint for a command: v(t + lead) and -k v_sensed; after its
    validity speed 0, yaw rate 0 (no sockets: the adapter's pure part)."""
    from roverguard.schemas.config import EngineConfig
    from roverguard.schemas.model import ModelParams

    engine = EngineConfig(vehicle="rover1", params=ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0))
    adapter = Px4ZenohAdapter(Px4ZenohConfig(command_lead_s=0.0), engine, session=SimpleNamespace())  # type: ignore[arg-type]
    decided = 1_000_000_000
    command = make_command(
        vehicle="rover1", reason="", k=0.1, a=1.0, v_target=2.1, v_basis=2.0,
        decided_ns=decided, valid_until_ns=decided + 100_000_000,
    )  # fmt: skip
    adapter._in_force = command
    adapter._v_sensed = 2.0
    speed, rate_cw, expired = adapter.setpoint_now(decided + 50_000_000)
    assert speed == pytest.approx(2.05) and rate_cw == pytest.approx(-0.2) and not expired
    assert adapter.setpoint_now(decided + 100_000_000) == (0.0, 0.0, True)


# -- who may put to PX4's inputs (deploy/zenoh/px4_acl.json5) ---------------------------
@pytest.mark.network
def test_only_the_gateway_puts_to_px4s_inputs(
    tmp_path: Path,
    wire: Px4Wire,
    secrets: dict[str, Path],  # noqa: F811 (test_zenoh_security's fixture)
) -> None:
    """The router with deploy/zenoh/px4_acl.json5: the gateway's put on the remapped
    input reaches PX4, the controller's does not, nor can it forge PX4's odometry. (On
    loopback every session arrives on "lo", so PX4 is named by its user here instead of
    its interface.)"""
    acl = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "px4_acl.json5"
    text = acl.read_text()
    assert '{ id: "px4", interfaces: ["eth1"] }' in text
    local = tmp_path / "px4_acl.json5"
    local.write_text(text.replace('interfaces: ["eth1"]', 'usernames: ["vehicle"]'))
    top = Topology()
    try:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        top.open(
            router_config(
                listen=[endpoint], access_control_file=local, dictionary_file=secrets["dictionary"]
            )
        )
        px4 = top.open(client(endpoint, usrpwd=secrets["vehicle"]))
        gateway = top.open(client(endpoint, usrpwd=secrets["gateway"]))
        controller = top.open(client(endpoint, usrpwd=secrets["controller"]))
        speed_key, odometry_key = wire.keys[SPEED_SETPOINT], wire.keys[VEHICLE_ODOMETRY]
        inputs = top.subscribe(px4, speed_key)
        assert deliver(gateway, speed_key, inputs, "gateway")
        assert_denied(
            lambda p: controller.put(speed_key, p), lambda m: gateway.put(speed_key, m), inputs
        )
        odometry = top.subscribe(gateway, odometry_key)
        assert deliver(px4, odometry_key, odometry, "px4")
        assert_denied(
            lambda p: controller.put(odometry_key, p), lambda m: px4.put(odometry_key, m), odometry
        )
    finally:
        top.close()

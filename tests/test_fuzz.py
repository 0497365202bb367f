"""The fuzz campaign (bench/fuzz.py) at a small N, hypothesis properties per input path,
and one regression test per bug the campaign found (each failed before its fix)."""

from __future__ import annotations

import json
import math
import random
import sys
from pathlib import Path
from typing import Any

import msgspec
import pytest
from commands import make_command

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from roverguard.gateway.check import check_line  # noqa: E402
from roverguard.gateway.engine import Clock, Engine  # noqa: E402
from roverguard.gateway.plan import PlanError, plan_from_bytes  # noqa: E402
from roverguard.gateway.service import ConfigError, build, load_config  # noqa: E402
from roverguard.schemas.check import CheckError  # noqa: E402
from roverguard.schemas.config import EngineConfig  # noqa: E402
from roverguard.schemas.messages import Setpoint, StateSample  # noqa: E402

from bench import fuzz  # noqa: E402

PATHS = fuzz.PATHS
SMALL_N = 2000
PROPERTY = settings(
    derandomize=True,
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _assert_clean(stats: fuzz.Stats) -> None:
    unknown = stats.unknown_findings()
    assert not unknown, fuzz.report({stats.path: stats})
    assert stats.hangs == 0
    assert stats.record_errors == 0, fuzz.report({stats.path: stats})


# -- the campaign, small ---------------------------------------------------------------
@pytest.mark.parametrize("path", PATHS)
def test_campaign_small(path: str) -> None:
    results, _wall = fuzz.campaign(SMALL_N, [path], seed=7, jobs=1, chunk=SMALL_N)
    stats = results[path]
    assert stats.inputs == SMALL_N
    _assert_clean(stats)
    # Zero of these except the known bugs, whose signatures name the category.
    for category, count in (
        ("crash", stats.crashes),
        ("malformed-accepted", stats.malformed_accepted),
        ("unsound-accepted", stats.unsound_accepted),
    ):
        known = sum(n for s, n in stats.signatures.items() if s.startswith(category + ":"))
        assert count == known
    assert stats.unsound_accepted == 0
    # Both outcomes are exercised.
    assert stats.accepted > SMALL_N // 50, fuzz.report(results)
    assert stats.rejected > SMALL_N // 50


def test_campaign_is_deterministic() -> None:
    one, _ = fuzz.campaign(300, ["setpoint-json", "check"], seed=3, jobs=1, chunk=300)
    two, _ = fuzz.campaign(300, ["setpoint-json", "check"], seed=3, jobs=1, chunk=300)
    for path in one:
        assert (one[path].accepted, one[path].reasons) == (two[path].accepted, two[path].reasons)


def test_cli_runs(capsys: pytest.CaptureFixture[str]) -> None:
    code = fuzz.main(["--n", "50", "--paths", "setpoint-msgpack", "check", "--jobs", "1"])
    out = capsys.readouterr().out
    assert "setpoint-msgpack" in out and "check" in out
    assert code == 0


# -- hypothesis, per path ----------------------------------------------------------------
_HARNESSES: dict[str, fuzz.Harness] = {}


def _harness(path: str) -> fuzz.Harness:
    if path not in _HARNESSES:
        _HARNESSES[path] = fuzz.make_harness(path, random.Random(f"hypothesis/{path}"))
    return _HARNESSES[path]


def _feed(path: str, data: bytes) -> None:
    stats = fuzz.Stats(path)
    fuzz.feed(_harness(path), data, stats)
    _assert_clean(stats)


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from(fuzz.SPECIAL_FLOATS),
)
scalars = st.one_of(numbers, st.text(max_size=80), st.booleans(), st.none())
anything = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _perturbed(base: dict[str, Any]) -> st.SearchStrategy[dict[str, Any]]:
    """The valid object with any subset of its values replaced, keys dropped or added."""
    keys = sorted(base)

    def build_(
        replacements: dict[str, Any], drop: list[str], extra: dict[str, Any]
    ) -> dict[str, Any]:
        out = {k: v for k, v in base.items() if k not in drop}
        out.update({k: v for k, v in replacements.items() if k in out})
        out.update(extra)
        return out

    return st.builds(
        build_,
        st.dictionaries(st.sampled_from(keys), st.one_of(numbers, scalars, anything), max_size=3),
        st.lists(st.sampled_from(keys), max_size=2),
        st.dictionaries(st.sampled_from(["extra", "K", *keys]), anything, max_size=1),
    )


def _valid(path: str) -> dict[str, Any]:
    h = _harness(path)
    if isinstance(h, fuzz.SetpointHarness):
        return h.valid_setpoint()
    if isinstance(h, fuzz.StateHarness):
        return h.valid_state()
    if isinstance(h, fuzz.CheckHarness):
        return h.valid_line()
    if isinstance(h, fuzz.PlanHarness):
        return json.loads(json.dumps(fuzz.PLAN_DICT))
    return json.loads(json.dumps(fuzz.CONFIG_DICT))


def _encode(path: str, obj: Any) -> bytes:
    if path.endswith("msgpack"):
        return fuzz.encode_msgpack(obj)
    if path in ("plan-toml", "config-toml"):
        return fuzz.encode_toml(obj)
    return fuzz.encode_json(obj, random.Random(0))


def _property(path: str) -> Any:
    base = _valid(path)
    structured = _perturbed(base).map(lambda obj: _encode(path, obj))
    if path == "config-toml":  # perturb inside the sections too
        engine = _perturbed(base["engine"]).map(lambda e: _encode(path, {**base, "engine": e}))
        structured = st.one_of(structured, engine)
    if path.startswith("plan-"):
        wp = _perturbed(base["waypoints"][1]).map(
            lambda w: _encode(
                path, {**base, "waypoints": [base["waypoints"][0], w, *base["waypoints"][2:]]}
            )
        )
        structured = st.one_of(structured, wp)
    strategy = st.one_of(structured, st.binary(max_size=300))

    @PROPERTY
    @given(data=strategy)
    def prop(data: bytes) -> None:
        _feed(path, data)

    return prop


@pytest.mark.parametrize("path", [p for p in PATHS if p != "mavlink"])
def test_property(path: str) -> None:
    _property(path)()


@PROPERTY
@given(frame=st.binary(max_size=120), side=st.sampled_from([b"C", b"V"]))
def test_property_mavlink_raw(frame: bytes, side: bytes) -> None:
    _feed("mavlink", side + frame)


@PROPERTY
@given(
    mask=st.integers(0, 65535),
    frame=st.integers(0, 255),
    values=st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=4, max_size=4
    ),
)
def test_property_mavlink_position_target(mask: int, frame: int, values: list[float]) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    vx, vy, yaw, rate = values
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, yaw, rate
    )
    _feed("mavlink", b"C" + msg.pack(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)))


# -- the validator agrees with the schemas on the fixtures ------------------------------------
def test_validator_accepts_the_fixtures() -> None:
    fuzz.validate_plan(fuzz.PLAN_DICT)
    for plan in fuzz.EXTRA_PLANS:
        fuzz.validate_plan(plan)
        plan_from_bytes(json.dumps(plan).encode(), "json")
    fuzz.validate_config(fuzz.CONFIG_DICT)
    h = fuzz.make_harness("setpoint-json", random.Random(1))
    assert isinstance(h, fuzz.SetpointHarness)
    Setpoint(**fuzz.validate_setpoint(h.valid_setpoint()))
    StateSample(**fuzz.validate_state(h.valid_state()))


def test_oracle_catches_an_unsound_accept() -> None:
    """The exact check is not vacuous: a decision outside the annulus fails it."""
    p = fuzz.PARAMS
    assert fuzz.ctrl_holds([10.0, 0.0, 1.0, 0.0, 0.0, 0.0, 4.0, p.A, p.B, p.T, p.eps])
    assert not fuzz.ctrl_holds([10.0, 0.0, 1.0, 0.5, 0.0, 0.0, 4.0, p.A, p.B, p.T, p.eps])
    assert not fuzz.ctrl_holds([10.0, 0.0, 1.0, math.nan, 0.0, 0.0, 4.0, p.A, p.B, p.T, p.eps])


# -- regressions: bugs the campaign found, fixed ---------------------------------------------------
def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_bug_config_not_utf8(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        load_config(_write(tmp_path, "g.toml", b'plan = "\xff"\n'))


def test_bug_config_deep_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        load_config(_write(tmp_path, "g.toml", b"plan = " + b"[" * 1000 + b"]" * 1000 + b"\n"))


def test_bug_plan_deep_toml() -> None:
    with pytest.raises(PlanError):
        plan_from_bytes(b"name = " + b"[" * 1000 + b"]" * 1000 + b"\n", "toml")


def test_bug_plan_deep_json_in_union() -> None:
    data = b'{"segments":[{"kind":' + b"[" * 100_000 + b"]" * 100_000 + b"}]}"
    with pytest.raises(PlanError):
        plan_from_bytes(data, "json")


def test_bug_check_line_deep_json() -> None:
    reply = check_line(b'{"kind":' + b"[" * 100_000 + b"]" * 100_000 + b"}")
    assert isinstance(reply, CheckError)


def test_bug_plan_arc_subnormal_curvature() -> None:
    data = json.loads(json.dumps(fuzz.PLAN_DICT))
    data["segments"][2]["k"] = 5e-324
    with pytest.raises(PlanError):
        plan_from_bytes(json.dumps(data).encode(), "json")


def test_bug_config_rotate_mib_huge(tmp_path: Path) -> None:
    plan = _write(tmp_path, "plan.json", json.dumps(fuzz.PLAN_DICT).encode())
    config = {**fuzz.CONFIG_DICT, "plan": str(plan)}
    config = {k: v for k, v in config.items() if k not in ("zenoh", "mavlink")}
    config["log"] = {**config["log"], "rotate_mib": 1e308, "directory": str(tmp_path / "logs")}
    with pytest.raises(ConfigError):
        build(_write(tmp_path, "g.toml", fuzz.encode_toml(config)))


def test_bug_engine_huge_finite_pose() -> None:
    engine = Engine(EngineConfig(vehicle="rover1", params=fuzz.PARAMS), fuzz.PLAN)
    now = Clock(10**12, 1_700_000_000 * 10**9)
    state = StateSample(
        vehicle="rover1", seq=1, stamp_ns=now.wall_ns, east=1.0, north=0.0, psi=0.0, v=1.0
    )
    engine.on_state(state, now)
    engine.on_setpoint(
        Setpoint(vehicle="rover1", seq=1, stamp_ns=now.wall_ns + 1, waypoint="w1", k=0.0, a=0.0),
        now,
    )
    huge = StateSample(
        vehicle="rover1",
        seq=2,
        stamp_ns=now.wall_ns + 2,
        east=-1.7e308,
        north=1.7e308,
        psi=0.7,
        v=1.0,
    )
    engine.on_state(huge, now)  # raises ValueError: empty or non-finite box [-inf, nan]
    outcome = engine.on_setpoint(
        Setpoint(vehicle="rover1", seq=3, stamp_ns=now.wall_ns + 3, waypoint="w1", k=0.0, a=0.0),
        now,
    )
    assert outcome.command is not None and outcome.command.source == "fallback"


def test_bug_vehicle_id_trailing_newline() -> None:
    with pytest.raises(msgspec.ValidationError):
        msgspec.json.decode(
            b'{"vehicle":"rover1\\n","seq":1,"stamp_ns":1,"waypoint":"w1","k":0,"a":0}',
            type=Setpoint,
        )


def test_bug_check_line_huge_curvature() -> None:
    line = (
        b'{"kind":"ctrl","params":{"A":0.1665207721583054,"B":2.0,"T":0.1,"eps":0.5},'
        b'"v":1.1923240157867636,"waypoint":{"x":0.5,"y":0.0,"vl":1.1923240157867636,'
        b'"vh":1.7923240157867637},"k":1.7976931348623157e+308,"a":-2.0}'
    )
    reply = check_line(line, admissible=True)  # admissible.breakpoints: (1 + |k| eps) ** 2
    assert not isinstance(reply, CheckError) and not reply.ok


def test_bug_plan_toml_huge_integer_literal() -> None:
    with pytest.raises(PlanError):
        plan_from_bytes(b"name = " + b"1" * 5000 + b"\n", "toml")


def test_bug_config_huge_integer_literal(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        load_config(_write(tmp_path, "g.toml", b"plan = " + b"1" * 5000 + b"\n"))


def test_mavlink_connection_port_and_newline_are_checked() -> None:
    from roverguard.schemas.mavlink import MavlinkConfig

    for bad in ("udpin:127.0.0.1:99999", "udpin:127.0.0.1:14540\n"):
        with pytest.raises(ValueError, match="connection string"):
            MavlinkConfig(controller=bad, vehicle="udpout:127.0.0.1:14557")
    assert MavlinkConfig(controller="udpin:127.0.0.1:65535", vehicle="/dev/ttyACM0")


def test_bug_mavlink_yaw_rate_overflows_float32() -> None:
    """LOCAL_POSITION_NED carries float32 speeds up to 3.4e38 (finite); with a curvature
    above 1/sqrt(2) in force, -k |(vx, vy)| is beyond float32, struct.pack raises
    OverflowError and the re-send of the command in force is lost (ArduPilot holds the
    previous target for 3 s). The bridge must send some frame for the state read (a
    bounded yaw rate, or the stop) without raising."""
    import random

    harness = fuzz.MavlinkHarness(random.Random(1))
    bridge, m = harness.bridge, harness.m
    now = bridge._mono()
    brake_steer = make_command(
        vehicle=fuzz.VEHICLE, source="fallback", reason="brake-steer", waypoint="w1",
        k=2.0, a=-1.0, v_basis=1.0, decided_ns=now, valid_until_ns=now + 10**8,
        valid_until_wall_ns=10**18,
    )  # fmt: skip
    bridge.send_command(brake_steer)
    before = len(harness.to_vehicle)
    huge = 3.4028234663852886e38
    msg = m.MAVLink_local_position_ned_message(harness.vehicle_boot_ms(), 0, 0, 0, huge, huge, 0)
    frame = msg.pack(harness.senders[harness.VEHICLE_SYSID])
    bridge._on_vehicle_message(harness.parser.decode(bytearray(frame)))
    sent = [harness.parser.decode(bytearray(b)) for b in harness.to_vehicle[before:]]
    assert any(f.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for f in sent)

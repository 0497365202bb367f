"""Fuzzing every input path (issue: "Fuzzing every input path").

    python -m bench.fuzz [--n N] [--paths P ...] [--seed S] [--jobs J]

An in-process campaign, deterministic by seed, N generated inputs per path (default
10^6), spread over the machine's cores. Paths:

- ``setpoint-msgpack``, ``setpoint-json``: payloads through the Zenoh bridge's decode
  (``ZenohBridge._on_setpoint`` with a fake sample) into a real Gateway + Engine;
- ``state-msgpack``, ``state-json``: likewise through ``_on_state``;
- ``plan-json``: the Zenoh plan channel, ``plan_from_bytes(data, "json")``;
- ``plan-toml``: plan files, ``plan_from_bytes(data, "toml")``;
- ``config-toml``: gateway config files through ``load_config`` (bytes written to a file);
- ``check``: ``roverguard check`` lines through ``check_line``;
- ``mavlink``: random and mutated MAVLink frames through pymavlink's parser into the
  MAVLink bridge's controller and vehicle handlers (routing, mapping, the gateway).

Generators: mostly structure-aware mutations of valid inputs (drop / add / rename
fields, wrong types, NaN / inf / huge / negative / subnormal numbers, -0.0, long
strings, unicode, deep nesting, duplicate keys, ints for floats and back), byte-level
mutations of valid encodings (truncation, bit flips, splices), raw random bytes, and a
good share of valid, monitor-passing inputs so that acceptance is exercised.

Oracles, per input: no exception but the documented error types; no input slower than
1 s; every rejection has a non-empty reason, and the gateway paths write exactly one
decision / state / rejected-input record per input; nothing malformed is accepted, by
an independent validator (``json`` / untyped msgspec decode plus explicit field, type,
finiteness and bound checks written from the schemas); every accepted setpoint's
recorded inputs satisfy the exact (rational) controller monitor, and ``check`` verdicts
equal the exact formula. Validator disagreements (well-formed but rejected at decode,
or decoded but malformed by the validator) are counted and shown with examples.

Known bugs (found by this campaign, reported, not yet fixed) are listed in
``KNOWN_BUGS`` by finding signature; ``tests/test_fuzz.py`` fails on any other finding.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import math
import multiprocessing
import operator
import os
import random
import re
import struct
import sys
import tempfile
import time
import tomllib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import msgspec
from roverguard.gateway.engine import Clock, Engine
from roverguard.gateway.plan import PlanError, plan_from_bytes
from roverguard.gateway.runtime import (
    DECISION_TOPIC,
    REJECTED_TOPIC,
    SETPOINT_TOPIC,
    STATE_TOPIC,
    Gateway,
)
from roverguard.monitor.evaluate import compile_exact
from roverguard.monitor.model import CTRL_MONITOR, PLANT_MONITOR
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.log import record_kind
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.schemas.model import ModelParams

HANG_S = 1.0
PATHS = (
    "setpoint-msgpack",
    "setpoint-json",
    "state-msgpack",
    "state-json",
    "plan-json",
    "plan-toml",
    "config-toml",
    "check",
    "mavlink",
)

DISAGREEMENTS = ("mf-decoded:", "wf-rejected:")
# Findings already reported (signature -> short description). Tests fail on others.
KNOWN_BUGS: dict[str, str] = {
    # None open. Fixed (regression tests in tests/test_fuzz.py): deep TOML/JSON nesting,
    # non-UTF-8 config, subnormal arc curvature, --admissible overflow, huge finite
    # poses, rotate_mib = 1e308 / inf, ids and connection strings with a trailing
    # newline, ports > 65535, ints beyond int64, TOML ints of > 4300 digits.
}

# ---------------------------------------------------------------------------------------
# Fixtures: the model's constants, a plan with a branch, an engine config.
VEHICLE = "rover1"
PARAMS = ModelParams(A=1.0, B=2.0, T=0.1, eps=0.5)
PLANS_DIR = Path(__file__).parent / "plans"
"""The fixture plans, as the plan files they stand for: ``fuzz.toml`` (with a branch and
arcs, the one the gateway paths drive) and the extra ones the plan paths mutate too."""
PLAN_DICT: dict[str, Any] = tomllib.loads((PLANS_DIR / "fuzz.toml").read_text())
PLAN = plan_from_bytes(json.dumps(PLAN_DICT).encode(), "json", "fuzz fixture")
PLAN_WAYPOINTS = {w["id"]: w for w in PLAN_DICT["waypoints"]}
PLAN_SUCCESSORS: dict[str, list[str]] = {}
for _s in PLAN_DICT["segments"]:
    PLAN_SUCCESSORS.setdefault(_s["from"], []).append(_s["to"])

EXTRA_PLANS: list[dict[str, Any]] = [
    tomllib.loads((PLANS_DIR / f"{name}.toml").read_text()) for name in ("square", "half_circle")
]

CONFIG_DICT: dict[str, Any] = {
    "plan": "plan.toml",
    "status_interval_s": 1.0,
    "tick_s": 0.002,
    "engine": {
        "vehicle": VEHICLE,
        "max_setpoint_age_s": 0.05,
        "max_clock_skew_s": 0.02,
        "max_state_age_s": 0.05,
        "watchdog_guard_s": 0.01,
        "fallback_policy": "brake",
        "params": {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0},
    },
    "log": {
        "directory": "logs",
        "enabled": True,
        "stem": "roverguard",
        "rotate_mib": 256,
        "rotate_s": 3600,
        "hmac_key_file": "",
        "queue_limit": 65536,
    },
    "zenoh": {
        "enabled": True,
        "mode": "peer",
        "listen": ["tcp/127.0.0.1:7447"],
        "connect": [],
        "prefix": "roverguard",
        "encoding": "msgpack",
        "multicast_scouting": False,
    },
    "mavlink": {
        "controller": "udpin:127.0.0.1:14540",
        "vehicle": "udpout:127.0.0.1:14557",
        "enabled": True,
        "wp_speed": 2.0,
        "baud": 115200,
        "controller_system_ids": [255, 1],
        "vehicle_system_id": 1,
        "vehicle_component_id": 1,
        "gateway_system_id": 240,
        "gateway_component_id": 191,
        "heading_gain": 2.0,
        "command_frame": "body_ned",
        "allowed_custom_modes": [4, 15, 393216],
        "relay_extra": ["NAMED_VALUE_FLOAT"],
        "state_source": "local_position_ned",
        "max_attitude_age_s": 0.1,
        "pos_err_m": 0.0,
        "v_err_mps": 0.0,
        "heartbeat_period_s": 1.0,
        "recv_timeout_s": 0.05,
    },
}

_CTRL_EXACT = compile_exact(CTRL_MONITOR)
FEAS_CLAUSES = tuple(i for i, c in enumerate(CTRL_MONITOR.clauses) if not c.name.startswith("Go"))
_PLANT_EXACT = compile_exact(PLANT_MONITOR)


def ctrl_holds(values: list[float]) -> bool:
    """The exact (rational) controller monitor at a point (CTRL_MONITOR input order)."""
    try:
        return all(_CTRL_EXACT(values)[0])
    except (ValueError, OverflowError, ZeroDivisionError):  # non-finite: not accepted
        return False


def box_failure(rel: Any, k: float, a: float, p: ModelParams) -> str:
    """Where the exact controller monitor fails on an accepted relative box: its
    centre, or (with real sensing error) one of its corners; "" if nowhere."""
    params = [p.A, p.B, p.T, p.eps]
    if not ctrl_holds([rel.x, rel.y, rel.v, k, a, rel.vl, rel.vh, *params]):
        return f"relative={rel}"
    if rel.dxy > 1e-9 or rel.dv > 0.0:
        d = rel.dxy
        for cx in (rel.x - d, rel.x + d):
            for cy in (rel.y - d, rel.y + d):
                for cv in {max(0.0, rel.v - rel.dv), rel.v + rel.dv}:
                    if not ctrl_holds([cx, cy, cv, k, a, rel.vl, rel.vh, *params]):
                        return f"corner ({cx},{cy},{cv}) of {rel}"
    return ""


def executed_acceleration(a: float, v_low: float, tau: float) -> float:
    """The acceleration a braking decision executes over the ``tau`` left of its cycle
    from the lowest speed ``v_low`` (docs/model.md "Plant": v >= 0, the actuators never
    reverse): a profile that would pass below 0 stops at 0, so the plant monitor is
    evaluated with the braking that just reaches 0 (0 for a rover at rest), as the
    engine does -- a rover parked under a brake command is no plant failure."""
    if a >= 0.0 or tau <= 0.0 or v_low + a * tau >= 0.0:
        return a
    if v_low == 0.0:
        return 0.0
    executed = max(a, math.nextafter(-v_low / tau, 0.0))
    while executed < 0.0 and v_low + executed * tau < 0.0:
        executed = math.nextafter(executed, 0.0)
    return executed


def plant_holds(values: list[float]) -> bool:
    try:
        return all(_PLANT_EXACT(values)[0])
    except (ValueError, OverflowError, ZeroDivisionError):
        return False


# ---------------------------------------------------------------------------------------
# Statistics and findings.
@dataclass
class Stats:
    path: str
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    crashes: int = 0
    hangs: int = 0
    malformed_accepted: int = 0
    unsound_accepted: int = 0
    record_errors: int = 0  # not exactly one record, or an empty reason
    wf_rejected: int = 0  # validator: well-formed; system: rejected at decode
    mf_decoded: int = 0  # validator: malformed; system: decoded it
    other: int = 0  # other oracle failures (exact verdict mismatches, wrong echo ...)
    max_time_s: float = 0.0
    cpu_s: float = 0.0
    notes: Counter[str] = field(default_factory=Counter)
    reasons: Counter[str] = field(default_factory=Counter)
    findings: dict[str, list[str]] = field(default_factory=dict)
    signatures: Counter[str] = field(default_factory=Counter)

    def finding(self, category: str, detail: str, data: bytes, tag: str = "") -> None:
        signature = f"{category}:{self.path}" + (f":{tag}" if tag else "")
        self.signatures[signature] += 1
        examples = self.findings.setdefault(signature, [])
        if len(examples) < 3:
            examples.append(f"{detail} | input={_show(data)}")

    def rejection(
        self, reason: str, data: bytes, *, reasoned: bool = True, evidence: str = ""
    ) -> None:
        """One input rejected for ``reason``; unless ``reasoned`` (its record or reply says
        why), also a record error and an ``empty-reason`` finding with ``evidence``."""
        self.rejected += 1
        self.reasons[reason] += 1
        if not reasoned:
            self.record_errors += 1
            self.finding("empty-reason", evidence, data)

    def merge(self, other: Stats) -> None:
        for name in [
            "inputs",
            "accepted",
            "rejected",
            "crashes",
            "hangs",
            "malformed_accepted",
            "unsound_accepted",
            "record_errors",
            "wf_rejected",
            "mf_decoded",
            "other",
        ]:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.max_time_s = max(self.max_time_s, other.max_time_s)
        self.cpu_s += other.cpu_s
        self.notes.update(other.notes)
        self.reasons.update(other.reasons)
        self.signatures.update(other.signatures)
        for key, examples in other.findings.items():
            mine = self.findings.setdefault(key, [])
            mine.extend(examples[: max(0, 3 - len(mine))])

    def unknown_findings(self) -> dict[str, int]:
        """Oracle failures not in KNOWN_BUGS (validator disagreements are reported, not
        failures: they are investigated by hand, see the module docstring)."""
        return {
            s: n
            for s, n in self.signatures.items()
            if s not in KNOWN_BUGS and not s.startswith(DISAGREEMENTS)
        }


def _show(data: bytes, limit: int = 300) -> str:
    text = repr(data[:limit])
    return text + (f"...(+{len(data) - limit} bytes)" if len(data) > limit else "")


# ---------------------------------------------------------------------------------------
# Generators: structure-aware mutation, encoders (JSON, msgpack, TOML), byte mutation.
class Deep:
    """A value nested n arrays deep (encoded directly, never recursed into)."""

    def __init__(self, n: int) -> None:
        self.n = n


class F32(float):
    """A float to be sent as msgpack float32."""


class DupDict(dict):  # type: ignore[type-arg]
    """A dict encoded with extra (duplicate) key-value pairs after its own."""

    extra: list[tuple[Any, Any]]


SPECIAL_FLOATS = [
    math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308,
    1e-300, 1e308, -1e308, 1.7976931348623157e308, -1.7976931348623157e308, 1e16,
    9007199254740993.0, -1.0, 1.0, 0.5, 1e-9, -1e-9, 100.0, 100.00000000000001, 3600.0,
    3600.0000000000005, 1e7, 10000000.000000002, 0.05, 0.05000000000000001, 60.0, 2.0**63,
]  # fmt: skip
FLOAT32_EXTREMES = [3.4028234663852886e38, -3.4028234663852886e38, 1e38, 1.1754943508222875e-38]
"""MAVLink's float fields are float32: the largest finite ones (1e308 does not pack)."""
SPECIAL_INTS = [
    0, 1, -1, 2, 15, 16, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32 - 1, 2**32,
    2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, 2**64, -(2**63), -(2**63) - 1, 10**30, -(10**30),
    10**400,
]  # fmt: skip
SPECIAL_STRINGS = [
    "", "x", "rover1", "rover1\n", " rover1", "rover 1", "w1", "w1\n", "s", "w2", "w3",
    "é", "\U0001f680", "\x00", "\ud800", "a~b#1", "../../etc/passwd", "r" * 64, "r" * 65,
    "w" * 200, "w" * 201, "NaN", "1.5", "ctrl", "plant", "line", "arc", "msgpack", "json",
    "peer", "brake", "project", "udpin:127.0.0.1:99999", "udpin:127.0.0.1:14540\n",
    "/dev/ttyACM0", "COM3", "tcp:h:1", "body_ned", "odometry",
]  # fmt: skip
WRONG_TYPES: list[Any] = [None, True, False, [], {}, [1, 2.5], {"a": 1}, "1", 1, 1.5]


class Mutator:
    """Structure-aware mutations of nested dicts and lists (deterministic by rng)."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng

    def value(self) -> Any:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(SPECIAL_FLOATS)
        if r < 0.5:
            return self.rng.choice(SPECIAL_INTS)
        if r < 0.7:
            return self.rng.choice(SPECIAL_STRINGS)
        if r < 0.8:
            return self.long_string()
        if r < 0.85:
            return Deep(self.rng.choice([3, 30, 200, 900, 3000, 100_000]))
        if r < 0.9:
            return F32(self.rng.choice(SPECIAL_FLOATS))
        return copy.deepcopy(self.rng.choice(WRONG_TYPES))  # never share a mutable

    def long_string(self) -> str:
        n = self.rng.choice([64, 65, 200, 201, 1000, 20_000])
        return self.rng.choice(["a", "é", "\U0001f680", "0"]) * n

    def numeric(self, v: Any) -> Any:
        rng = self.rng
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return self.value()
        op = rng.randrange(8)
        if op == 0:
            return -v
        if op == 1:
            return float(v) if isinstance(v, int) else int(v) if math.isfinite(v) else v
        if op == 2 and isinstance(v, float) and math.isfinite(v):
            return math.nextafter(v, rng.choice([math.inf, -math.inf]))
        if op == 3:
            return v * rng.choice([1e300, 1e-300, 2.0, 0.5, 1e9])
        if op == 4:
            return rng.choice(SPECIAL_FLOATS)
        if op == 5:
            return rng.choice(SPECIAL_INTS)
        if op == 6:
            return F32(v) if isinstance(v, float) else v + 1
        return v + rng.choice([-1, 1]) * rng.choice([1e-12, 1e-6, 1.0, 1e6])

    def mutate(self, root: Any, count: int) -> Any:
        for _ in range(count):
            root = self._mutate_once(root)
        return root

    def _slots(self, root: Any) -> list[tuple[Any, Any]]:
        """(parent, key) of every value (parent None: the root), breadth-limited."""
        slots: list[tuple[Any, Any]] = [(None, None)]
        stack = [root]
        while stack and len(slots) < 400:
            node = stack.pop()
            if isinstance(node, dict):
                for key, val in node.items():
                    slots.append((node, key))
                    stack.append(val)
            elif isinstance(node, list):
                for i, val in enumerate(node):
                    slots.append((node, i))
                    stack.append(val)
        return slots

    def _mutate_once(self, root: Any) -> Any:
        rng = self.rng
        parent, key = rng.choice(self._slots(root))
        current = root if parent is None else parent[key]

        def put(new: Any) -> Any:
            if parent is None:
                return new
            parent[key] = new
            return root

        op = rng.random()
        if isinstance(current, dict) and op < 0.5:
            keys = list(current)
            sub = rng.random()
            if keys and sub < 0.35:
                del current[rng.choice(keys)]
            elif sub < 0.55:
                current[rng.choice(["extra", "K", "schema", "kind", "vehicle", "v"])] = self.value()
            elif keys and sub < 0.75:
                old = rng.choice(keys)
                new_key = rng.choice([old.upper(), old + "_", old[:-1], " " + old, old + "\x00"])
                current[new_key] = current.pop(old)
            else:
                dup = DupDict(current)
                dup.extra = [(rng.choice(keys) if keys else "x", self.value())]
                return put(dup)
            return root
        if isinstance(current, list) and op < 0.5:
            sub = rng.random()
            if current and sub < 0.3:
                del current[rng.randrange(len(current))]
            elif current and sub < 0.6:
                current.append(json.loads(json.dumps(rng.choice(current), default=str)))
            elif sub < 0.7:
                current.clear()
            else:
                current.insert(rng.randrange(len(current) + 1), self.value())
            return root
        if isinstance(current, (int, float)) and not isinstance(current, bool) and op < 0.75:
            try:
                return put(self.numeric(current))
            except (OverflowError, ValueError):  # huge ints: not a float operand
                return put(self.value())
        return put(self.value())


def encode_json(obj: Any, rng: random.Random) -> bytes:
    parts: list[str] = []
    ascii_only = rng.random() < 0.5

    def emit(v: Any) -> None:
        if isinstance(v, Deep):
            parts.append("[" * v.n + "]" * v.n)
        elif isinstance(v, dict):
            pairs = list(v.items()) + list(getattr(v, "extra", []))
            parts.append("{")
            for i, (k, item) in enumerate(pairs):
                if i:
                    parts.append(",")
                parts.append(json.dumps(str(k), ensure_ascii=ascii_only))
                parts.append(":")
                emit(item)
            parts.append("}")
        elif isinstance(v, list):
            parts.append("[")
            for i, item in enumerate(v):
                if i:
                    parts.append(",")
                emit(item)
            parts.append("]")
        elif isinstance(v, bool) or v is None:
            parts.append(json.dumps(v))
        elif isinstance(v, float):
            if math.isnan(v):
                parts.append("NaN")
            elif math.isinf(v):
                parts.append(rng.choice(["Infinity", "1e400"]) if v > 0 else "-1e999")
            else:
                parts.append(repr(float(v)))
        elif isinstance(v, int):
            parts.append(str(v))
        else:
            parts.append(json.dumps(str(v), ensure_ascii=ascii_only))

    emit(obj)
    return "".join(parts).encode("utf-8", "surrogatepass")


def _mp_len(n: int, fix: int | None, tags: tuple[int, int, int], fix_max: int) -> bytes:
    if fix is not None and n <= fix_max:
        return bytes([fix | n])
    if n < 256 and tags[0]:
        return bytes([tags[0], n])
    if n < 65536:
        return bytes([tags[1]]) + struct.pack(">H", n)
    return bytes([tags[2]]) + struct.pack(">I", n)


def encode_msgpack(obj: Any) -> bytes:
    out = bytearray()

    def emit(v: Any) -> None:
        if isinstance(v, Deep):
            out.extend(b"\x91" * min(v.n, 100_000))
            out.append(0xC0)
        elif isinstance(v, dict):
            pairs = list(v.items()) + list(getattr(v, "extra", []))
            out.extend(_mp_len(len(pairs), 0x80, (0, 0xDE, 0xDF), 15))
            for k, item in pairs:
                emit(k)
                emit(item)
        elif isinstance(v, list):
            out.extend(_mp_len(len(v), 0x90, (0, 0xDC, 0xDD), 15))
            for item in v:
                emit(item)
        elif isinstance(v, F32):
            out.append(0xCA)
            out.extend(
                struct.pack(">f", v)
                if abs(v) < 3.4e38 or not math.isfinite(v)
                else b"\x7f\x7f\xff\xff"
            )
        elif isinstance(v, str):
            raw = v.encode("utf-8", "surrogatepass")
            out.extend(_mp_len(len(raw), 0xA0, (0xD9, 0xDA, 0xDB), 31))
            out.extend(raw)
        else:
            try:
                out.extend(msgspec.msgpack.encode(v))
            except (OverflowError, TypeError):
                emit(str(v))

    emit(obj)
    return bytes(out)


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_key(k: Any) -> str:
    k = str(k)
    return k if _BARE_KEY.fullmatch(k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, Deep):
        return "[" * min(v.n, 20_000) + "]" * min(v.n, 20_000)
    if isinstance(v, dict):
        pairs = list(v.items()) + list(getattr(v, "extra", []))
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in pairs) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        return "{}"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(float(v))
    if isinstance(v, int):
        return str(v)
    return json.dumps(str(v))


def encode_toml(obj: Any) -> bytes:
    """Top-level keys as ``key = value`` lines (tables inline); duplicate keys repeat."""
    if not isinstance(obj, dict):
        return f"value = {_toml_value(obj)}\n".encode("utf-8", "surrogatepass")
    pairs = list(obj.items()) + list(getattr(obj, "extra", []))
    text = "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in pairs)
    return text.encode("utf-8", "surrogatepass")


def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(6)
        if op == 0 and buf:
            del buf[rng.randrange(len(buf)) :]  # truncation
        elif op == 1 and buf:
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(buf))
                buf[i] ^= 1 << rng.randrange(8)
        elif op == 2:
            i = rng.randrange(len(buf) + 1)
            buf[i:i] = rng.randbytes(rng.randint(1, 8))
        elif op == 3 and buf:
            i = rng.randrange(len(buf))
            del buf[i : i + rng.randint(1, 8)]
        elif op == 4 and buf:
            i, j = sorted(rng.randrange(len(buf)) for _ in range(2))
            buf[i:i] = buf[i:j]
        else:
            buf.extend(rng.choice([b"\x00", b"\n", b"}", b"]", b"\xff", b" ", b"\xc1"]))
    return bytes(buf)


def random_bytes(rng: random.Random) -> bytes:
    n = rng.choice([0, 1, 2, 8, 32, 128, 1024])
    return rng.randbytes(rng.randint(0, n))


def mix(rng: random.Random, valid: Any, encode: Any, *, valid_share: float = 0.35) -> bytes:
    """One input: valid, structure-mutated, byte-mutated or raw random bytes."""
    r = rng.random()
    if r < valid_share:
        return bytes(encode(valid))
    if r < 0.90:
        mutated = Mutator(rng).mutate(valid, rng.choice([1, 1, 1, 2, 3]))
        data = bytes(encode(mutated))
        return mutate_bytes(data, rng) if rng.random() < 0.15 else data
    if r < 0.95:
        return mutate_bytes(bytes(encode(valid)), rng)
    return random_bytes(rng)


# ---------------------------------------------------------------------------------------
# The independent validator: untyped decode, then explicit checks from the schemas.
class Bad(Exception):
    """Malformed by the validator; the message says what and where."""


class Tracker:
    """What the untyped decode saw that a schema check cannot (duplicate keys)."""

    def __init__(self) -> None:
        self.duplicates = False


def json_untyped(data: bytes, tracker: Tracker) -> Any:
    def pairs_hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        result: dict[str, Any] = {}
        for k, v in pairs:
            if k in result:
                tracker.duplicates = True
            result[k] = v  # last wins, as msgspec
        return result

    def no_constants(name: str) -> Any:
        raise Bad(f"not JSON: {name}")

    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise Bad(f"not UTF-8: {error.reason}") from None
    if re.search(r"[\ud800-\udfff]", text):
        raise Bad("lone surrogate")
    try:
        value = json.loads(text, object_pairs_hook=pairs_hook, parse_constant=no_constants)
    except (ValueError, RecursionError) as error:
        raise Bad(f"not JSON: {error}") from None
    _no_surrogates(value)
    return value


def _no_surrogates(value: Any, depth: int = 0) -> None:
    # JSON \ud800 escapes decode to lone surrogates, which are not Unicode scalar values.
    if depth > 200:
        return
    if isinstance(value, str):
        if re.search(r"[\ud800-\udfff]", value):
            raise Bad("lone surrogate in a string")
    elif isinstance(value, dict):
        for k, v in value.items():
            _no_surrogates(k, depth + 1)
            _no_surrogates(v, depth + 1)
    elif isinstance(value, list):
        for v in value:
            _no_surrogates(v, depth + 1)


def msgpack_untyped(data: bytes, tracker: Tracker) -> Any:
    try:
        value = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError) as error:
        raise Bad(f"not msgpack: {error}") from None
    if _msgpack_has_duplicates(data):
        tracker.duplicates = True
    return value


def _msgpack_has_duplicates(data: bytes) -> bool:
    # Cheap: a top-level fixmap whose decoded dict has fewer keys than its header says.
    if data and 0x80 <= data[0] <= 0x8F:
        try:
            decoded = msgspec.msgpack.decode(data)
        except Exception:
            return False
        return isinstance(decoded, dict) and len(decoded) < data[0] - 0x80
    return False


def toml_untyped(data: bytes) -> Any:
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise Bad(f"not UTF-8: {error.reason}") from None
    except (tomllib.TOMLDecodeError, RecursionError, ValueError) as error:
        raise Bad(f"not TOML: {error}") from None


INT64_MAX = 2**63 - 1
ID_CHARS = re.compile(r"[A-Za-z0-9_.-]+")
WAYPOINT_ID_CHARS = re.compile(r"[A-Za-z0-9_.:-]+")


def need_map(obj: Any, where: str, required: set[str], optional: set[str]) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise Bad(f"{where}: expected an object, got {type(obj).__name__}")
    for key in obj:
        if not isinstance(key, str):
            raise Bad(f"{where}: non-string key {key!r}")
        if key not in required and key not in optional:
            raise Bad(f"{where}: unknown field {key!r}")
    missing = required - set(obj)
    if missing:
        raise Bad(f"{where}: missing {sorted(missing)}")
    return obj


def an_int(v: Any, where: str, lo: int, hi: int = INT64_MAX) -> int:
    if type(v) is not int:
        raise Bad(f"{where}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise Bad(f"{where}: integer {v} outside [{lo}, {hi}]")
    return v


# a_float's bounds: the keyword, how it reads in an error, and the test it makes.
_FLOAT_BOUNDS: dict[str, tuple[str, Callable[[float, float], bool]]] = {
    "gt": (">", operator.gt),
    "ge": (">=", operator.ge),
    "le": ("<=", operator.le),
    "lt": ("<", operator.lt),
}


def a_float(v: Any, where: str, **bounds: float) -> float:
    """``v`` as a finite float that keeps ``bounds`` (keywords ``gt ge le lt``)."""
    if type(v) not in (int, float):
        raise Bad(f"{where}: expected a number, got {type(v).__name__}")
    try:
        x = float(v)
    except OverflowError:
        raise Bad(f"{where}: integer too large for a float") from None
    if not math.isfinite(x):
        raise Bad(f"{where}: not finite ({x})")
    for keyword, bound in bounds.items():
        symbol, holds = _FLOAT_BOUNDS[keyword]
        if not holds(x, bound):
            raise Bad(f"{where}: {x} not {symbol} {bound}")
    return x


def a_str(
    v: Any, where: str, lo: int = 0, hi: int | None = None, chars: re.Pattern[str] | None = None
) -> str:
    if type(v) is not str:
        raise Bad(f"{where}: expected a string, got {type(v).__name__}")
    if len(v) < lo or (hi is not None and len(v) > hi):
        raise Bad(f"{where}: length {len(v)} outside [{lo}, {hi}]")
    if chars is not None and not chars.fullmatch(v):
        raise Bad(f"{where}: characters outside {chars.pattern} in {v[:40]!r}")
    return v


def a_bool(v: Any, where: str) -> bool:
    if type(v) is not bool:
        raise Bad(f"{where}: expected a boolean, got {type(v).__name__}")
    return v


def one_of(v: Any, where: str, allowed: tuple[str, ...]) -> str:
    if type(v) is not str or v not in allowed:
        raise Bad(f"{where}: {v!r} not one of {allowed}")
    return v


def validate_setpoint(obj: Any) -> dict[str, Any]:
    fields = {"vehicle", "seq", "stamp_ns", "waypoint", "k", "a"}
    m = need_map(obj, "$", fields, set())
    return {
        "vehicle": a_str(m["vehicle"], "$.vehicle", 1, 64, ID_CHARS),
        "seq": an_int(m["seq"], "$.seq", 0),
        "stamp_ns": an_int(m["stamp_ns"], "$.stamp_ns", 0),
        "waypoint": a_str(m["waypoint"], "$.waypoint", 1, 200),
        "k": a_float(m["k"], "$.k"),
        "a": a_float(m["a"], "$.a"),
    }


def validate_state(obj: Any) -> dict[str, Any]:
    required = {"vehicle", "seq", "stamp_ns", "east", "north", "psi", "v"}
    m = need_map(obj, "$", required, {"pos_err", "v_err"})
    return {
        "vehicle": a_str(m["vehicle"], "$.vehicle", 1, 64, ID_CHARS),
        "seq": an_int(m["seq"], "$.seq", 0),
        "stamp_ns": an_int(m["stamp_ns"], "$.stamp_ns", 0),
        "east": a_float(m["east"], "$.east", ge=-1e7, le=1e7),
        "north": a_float(m["north"], "$.north", ge=-1e7, le=1e7),
        "psi": a_float(m["psi"], "$.psi", ge=-1e6, le=1e6),
        "v": a_float(m["v"], "$.v", ge=0.0, le=1e4),
        "pos_err": a_float(m.get("pos_err", 0.0), "$.pos_err", ge=0.0, le=1e6),
        "v_err": a_float(m.get("v_err", 0.0), "$.v_err", ge=0.0, le=1e4),
    }


def validate_params(obj: Any, where: str) -> dict[str, float]:
    m = need_map(obj, where, {"A", "B", "T", "eps"}, set())
    return {n: a_float(m[n], f"{where}.{n}", gt=0.0) for n in ("A", "B", "T", "eps")}


def validate_check(obj: Any) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise Bad("$: expected an object")
    kind = one_of(obj.get("kind"), "$.kind", ("ctrl", "plant"))
    names = {"kind", "params", "v", "waypoint", "k", "a"} | ({"t"} if kind == "plant" else set())
    m = need_map(obj, "$", names, set())
    wp = need_map(m["waypoint"], "$.waypoint", {"x", "y", "vl", "vh"}, set())
    out: dict[str, Any] = {
        "kind": kind,
        "params": validate_params(m["params"], "$.params"),
        "v": a_float(m["v"], "$.v", ge=0.0),
        "k": a_float(m["k"], "$.k"),
        "a": a_float(m["a"], "$.a"),
        "wp": {n: a_float(wp[n], f"$.waypoint.{n}") for n in ("x", "y", "vl", "vh")},
    }
    if kind == "plant":
        out["t"] = a_float(m["t"], "$.t")
    return out


def validate_plan(obj: Any) -> dict[str, Any]:
    """PlanFile's schema and the cross-record rules of gateway/plan.py (1)-(3)."""
    m = need_map(obj, "$", {"name", "start", "waypoints", "segments"}, {"schema_version"})
    a_str(m["name"], "$.name", 1, 200)
    start = a_str(m["start"], "$.start", 1, 64, WAYPOINT_ID_CHARS)
    if "schema_version" in m and (type(m["schema_version"]) is not int or m["schema_version"] != 1):
        raise Bad("$.schema_version: must be 1")
    wps, segs = m["waypoints"], m["segments"]
    if not isinstance(wps, list) or not 2 <= len(wps) <= 100_000:
        raise Bad("$.waypoints: expected an array of 2 to 100000")
    if not isinstance(segs, list) or not 1 <= len(segs) <= 100_000:
        raise Bad("$.segments: expected an array of 1 to 100000")
    by_id: dict[str, tuple[float, float]] = {}
    ids: list[str] = []
    for i, w in enumerate(wps):
        where = f"$.waypoints[{i}]"
        w = need_map(w, where, {"id", "east", "north", "vl", "vh"}, set())
        wid = a_str(w["id"], f"{where}.id", 1, 64, WAYPOINT_ID_CHARS)
        east = a_float(w["east"], f"{where}.east", ge=-1e7, le=1e7)
        north = a_float(w["north"], f"{where}.north", ge=-1e7, le=1e7)
        vl = a_float(w["vl"], f"{where}.vl", ge=0.0, le=100.0)
        vh = a_float(w["vh"], f"{where}.vh", ge=0.0, le=100.0)
        if not vl < vh:
            raise Bad(f"{where}: vl < vh needed")
        ids.append(wid)
        by_id.setdefault(wid, (east, north))
    parsed: list[tuple[str, str, float, bool]] = []
    for i, s in enumerate(segs):
        where = f"$.segments[{i}]"
        if not isinstance(s, dict):
            raise Bad(f"{where}: expected an object")
        kind = one_of(s.get("kind"), f"{where}.kind", ("line", "arc"))
        if kind == "line":
            s = need_map(s, where, {"kind", "from", "to"}, set())
            k, large = 0.0, False
        else:
            s = need_map(s, where, {"kind", "from", "to", "k"}, {"large"})
            k = a_float(s["k"], f"{where}.k", ge=-100.0, le=100.0)
            large = a_bool(s.get("large", False), f"{where}.large")
            if abs(k) < 1e-6:
                raise Bad(f"{where}: arc with |k| < 1e-6 (k = 0: a line)")
        a = a_str(s["from"], f"{where}.from", 1, 64, WAYPOINT_ID_CHARS)
        b = a_str(s["to"], f"{where}.to", 1, 64, WAYPOINT_ID_CHARS)
        if a == b:
            raise Bad(f"{where}: segment to itself")
        parsed.append((a, b, k, large))
    if len(set(ids)) != len(ids):
        raise Bad("duplicate waypoint id")
    if start not in by_id:
        raise Bad("unknown start")
    seen: set[tuple[str, str]] = set()
    successors: dict[str, list[str]] = {}
    for a, b, _k, _large in parsed:
        if a not in by_id or b not in by_id:
            raise Bad("segment refers to an unknown waypoint")
        if (a, b) in seen:
            raise Bad("duplicate segment")
        seen.add((a, b))
    for a, b, k, _large in parsed:
        (e0, n0), (e1, n1) = by_id[a], by_id[b]
        chord = math.hypot(e1 - e0, n1 - n0)
        if chord == 0.0:
            raise Bad("coincident waypoints")
        if k != 0.0 and chord * abs(k) / 2.0 > 1.0 + 1e-9:
            raise Bad("arc chord longer than its diameter")
        successors.setdefault(a, []).append(b)
    if start not in successors:
        raise Bad("start has no segment")
    reached, frontier = {start}, [start]
    while frontier:
        for nxt in successors.get(frontier.pop(), []):
            if nxt not in reached:
                reached.add(nxt)
                frontier.append(nxt)
    if reached != set(by_id):
        raise Bad("waypoint not reachable")
    return {"ids": set(by_id), "segments": parsed}


SECONDS = {"ge": 0.0, "le": 3600.0}
CONNECTION = re.compile(r"(?:(?:udpin|udpout|udp|tcp|tcpin):[^:\s]+:(\d{1,5})|/dev/\S+|COM\d+)")


def _connection(v: Any, where: str) -> str:
    s = a_str(v, where)
    match = CONNECTION.fullmatch(s)
    if not match:
        raise Bad(f"{where}: not a connection string: {s!r}")
    if match.group(1) is not None and not 0 <= int(match.group(1)) <= 65535:
        raise Bad(f"{where}: port {match.group(1)} > 65535")
    return s


def _str_list(v: Any, where: str) -> None:
    if not isinstance(v, list):
        raise Bad(f"{where}: expected an array")
    for i, item in enumerate(v):
        a_str(item, f"{where}[{i}]")


def _int_list(v: Any, where: str, lo: int, hi: int) -> None:
    if not isinstance(v, list):
        raise Bad(f"{where}: expected an array")
    for i, item in enumerate(v):
        an_int(item, f"{where}[{i}]", lo, hi)


def validate_config(obj: Any) -> None:
    top = need_map(
        obj, "$", {"plan", "engine"}, {"log", "zenoh", "mavlink", "status_interval_s", "tick_s"}
    )
    a_str(top["plan"], "$.plan")
    a_float(top.get("status_interval_s", 1.0), "$.status_interval_s", gt=0.0, le=3600.0)
    a_float(top.get("tick_s", 0.002), "$.tick_s", gt=0.0, le=0.05)
    eng = need_map(
        top["engine"],
        "$.engine",
        {"vehicle", "params"},
        {"max_setpoint_age_s", "max_clock_skew_s", "max_state_age_s", "watchdog_guard_s",
         "fallback_policy"},
    )  # fmt: skip
    a_str(eng["vehicle"], "$.engine.vehicle", 1, 64, ID_CHARS)
    params = validate_params(eng["params"], "$.engine.params")
    defaults = {"max_setpoint_age_s": 0.05, "max_clock_skew_s": 0.02, "max_state_age_s": 0.05}
    for name, default in defaults.items():
        a_float(eng.get(name, default), f"$.engine.{name}", **SECONDS)
    guard = a_float(eng.get("watchdog_guard_s", 0.01), "$.engine.watchdog_guard_s", **SECONDS)
    if not guard < params["T"]:
        raise Bad("$.engine: watchdog_guard_s >= T")
    one_of(eng.get("fallback_policy", "brake"), "$.engine.fallback_policy", ("brake", "project"))
    if "log" in top:
        log = need_map(
            top["log"],
            "$.log",
            set(),
            {"directory", "enabled", "stem", "rotate_mib", "rotate_s", "hmac_key_file",
             "queue_limit"},
        )  # fmt: skip
        for name in ("directory", "stem", "hmac_key_file"):
            if name in log:
                a_str(log[name], f"$.log.{name}")
        if "enabled" in log:
            a_bool(log["enabled"], "$.log.enabled")
        for name, top_value in (("rotate_mib", 1e6), ("rotate_s", 1e7)):
            if name in log:
                a_float(log[name], f"$.log.{name}", ge=0.0, le=top_value)
        if "queue_limit" in log:
            an_int(log["queue_limit"], "$.log.queue_limit", 16, 10_000_000)
    if "zenoh" in top:
        z = need_map(
            top["zenoh"],
            "$.zenoh",
            set(),
            {"enabled", "mode", "connect", "listen", "prefix", "encoding", "multicast_scouting",
             *ZENOH_FILES, "tls_verify_name"},
        )  # fmt: skip
        for name in ZENOH_FILES:
            if name in z:
                a_str(z[name], f"$.zenoh.{name}")
        for name in ("enabled", "multicast_scouting", "tls_verify_name"):
            if name in z:
                a_bool(z[name], f"$.zenoh.{name}")
        if "mode" in z:
            one_of(z["mode"], "$.zenoh.mode", ("peer", "client", "router"))
        if "encoding" in z:
            one_of(z["encoding"], "$.zenoh.encoding", ("msgpack", "json"))
        for name in ("connect", "listen"):
            if name in z:
                _str_list(z[name], f"$.zenoh.{name}")
        if "prefix" in z:
            a_str(z["prefix"], "$.zenoh.prefix")
    if "mavlink" in top:
        validate_mavlink_config(top["mavlink"])


ZENOH_FILES = (
    "config_file", "usrpwd_file", "tls_root_ca_file", "tls_cert_file", "tls_key_file",
    "access_control_file",
)  # fmt: skip


def validate_mavlink_config(obj: Any) -> None:
    optional = {
        "enabled", "wp_speed", "baud", "controller_system_ids", "vehicle_system_id",
        "vehicle_component_id", "gateway_system_id", "gateway_component_id", "heading_gain",
        "command_frame", "allowed_custom_modes", "relay_extra", "state_source",
        "max_attitude_age_s", "pos_err_m", "v_err_mps", "heartbeat_period_s", "recv_timeout_s",
        "controller_component_ids", "controller_signing_key_file", "vehicle_signing_key_file",
        "controller_signing_link_id", "vehicle_signing_link_id",
    }  # fmt: skip
    m = need_map(obj, "$.mavlink", {"controller", "vehicle"}, optional)
    w = "$.mavlink."
    _connection(m["controller"], w + "controller")
    _connection(m["vehicle"], w + "vehicle")
    if "enabled" in m:
        a_bool(m["enabled"], w + "enabled")
    a_float(m.get("wp_speed", 2.0), w + "wp_speed", gt=0.0)
    an_int(m.get("baud", 115200), w + "baud", 1, 10_000_000)
    _int_list(m.get("controller_system_ids", []), w + "controller_system_ids", 1, 255)
    if "vehicle_system_id" in m:
        an_int(m["vehicle_system_id"], w + "vehicle_system_id", 1, 255)
    an_int(m.get("vehicle_component_id", 1), w + "vehicle_component_id", 0, 255)
    an_int(m.get("gateway_system_id", 240), w + "gateway_system_id", 1, 255)
    an_int(m.get("gateway_component_id", 191), w + "gateway_component_id", 0, 255)
    a_float(m.get("heading_gain", 2.0), w + "heading_gain", gt=0.0, le=100.0)
    one_of(m.get("command_frame", "body_ned"), w + "command_frame", ("body_ned",))
    _int_list(m.get("allowed_custom_modes", []), w + "allowed_custom_modes", 0, 2**32 - 1)
    _str_list(m.get("relay_extra", []), w + "relay_extra")
    one_of(
        m.get("state_source", "local_position_ned"),
        w + "state_source",
        ("local_position_ned", "odometry"),
    )
    for name in ("max_attitude_age_s", "heartbeat_period_s", "recv_timeout_s"):
        a_float(m.get(name, 0.1), w + name, gt=0.0, le=60.0)
    for name in ("pos_err_m", "v_err_mps"):
        a_float(m.get(name, 0.0), w + name, ge=0.0)


def malformed_tag(reason: str) -> str:
    """A coarse class of a validator reason, for finding signatures."""
    if "not finite" in reason:
        return "non-finite"
    if "port" in reason:
        return "port"
    if ("characters outside" in reason or "connection" in reason) and "\\n'" in reason:
        return "newline"
    if "integer" in reason and "outside" in reason:
        return "int-range"
    return "other"


# ---------------------------------------------------------------------------------------
# Harnesses: one per path; ``run(data)`` feeds one input and applies the oracles.
class FakeLog:
    """The decision log's interface, in memory: records by topic."""

    def __init__(self) -> None:
        self.records: list[tuple[str, Any]] = []

    def register(self, topic: str, struct_type: Any) -> None:
        pass

    def write(self, topic: str, record: Any, log_time_ns: int) -> None:
        # By record kind (/decision for /rover1/decision): the checks below name kinds.
        self.records.append((record_kind(topic), record))

    def counters(self) -> Any:
        return SimpleNamespace(written=len(self.records), dropped=0, bytes=0)

    def close(self) -> None:
        pass


class FakeClock:
    """Monotonic and wall time that advance 1 us per reading."""

    def __init__(self, mono_ns: int, wall_ns: int) -> None:
        self.mono_ns = mono_ns
        self.wall_ns = wall_ns

    def __call__(self) -> Clock:
        self.mono_ns += 1000
        self.wall_ns += 1000
        return Clock(self.mono_ns, self.wall_ns)


class FakePayload:
    """What the Zenoh bridge reads of a zenoh.ZBytes: its length and its bytes."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def __len__(self) -> int:
        return len(self._data)

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    """What the Zenoh bridge reads of a zenoh.Sample."""

    def __init__(self, data: bytes, key: str) -> None:
        self.payload = FakePayload(data)
        self.key_expr = key


def relative(east: float, north: float, psi: float, wp: dict[str, Any]) -> tuple[float, float]:
    de, dn = wp["east"] - east, wp["north"] - north
    c, s = math.cos(psi), math.sin(psi)
    return (c * de + s * dn, -s * de + c * dn)


class Harness:
    path = ""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng

    def generate(self) -> bytes:
        raise NotImplementedError

    def run(self, data: bytes, stats: Stats) -> None:
        raise NotImplementedError


class ZenohHarness(Harness):
    """A real Gateway + Engine behind the Zenoh bridge's decode, fake clock and log."""

    epoch_length = 200
    channel = ""  # the Zenoh channel the subclass feeds: its path is "{channel}-{encoding}"

    def __init__(self, rng: random.Random, encoding: str) -> None:
        super().__init__(rng)
        from roverguard.adapters.zenoh_bridge import ZenohBridge
        from roverguard.schemas.zenoh import ZenohConfig

        self.path = f"{self.channel}-{encoding}"
        self.encoding = encoding
        self.bridge = ZenohBridge(ZenohConfig(encoding=encoding), VEHICLE)  # type: ignore[arg-type]
        self.encode = encode_msgpack if encoding == "msgpack" else (lambda o: encode_json(o, rng))
        self.count = 0
        self.new_epoch()

    def new_epoch(self) -> None:
        rng = self.rng
        policy = rng.choice(["brake", "project"])
        self.config = EngineConfig(vehicle=VEHICLE, params=PARAMS, fallback_policy=policy)  # type: ignore[arg-type]
        self.engine = Engine(self.config, PLAN)
        self.log = FakeLog()
        self.clock = FakeClock(10**12 + rng.randrange(10**9), 1_700_000_000 * 10**9)
        self.last_stamp = 0
        self.gateway = Gateway(self.engine, log=self.log, clock=self.clock)
        self.bridge._port = self.gateway
        self.state = self.valid_state()
        self.gateway.on_state(StateSample(**self.state), transport="fuzz")
        if rng.random() < 0.5:  # a decision in force, for the plant monitor
            self.gateway.on_setpoint(Setpoint(**self.valid_setpoint()), transport="fuzz")

    def valid_state(self) -> dict[str, Any]:
        rng = self.rng
        err = rng.random() < 0.2
        return {
            "vehicle": VEHICLE,
            "seq": rng.randrange(10**6),
            "stamp_ns": self.clock.wall_ns - rng.randrange(20_000_000),
            "east": rng.uniform(0.0, 28.0),
            "north": rng.uniform(-0.3, 0.3),
            "psi": rng.uniform(-0.03, 0.03),
            "v": rng.choice([0.0, rng.uniform(0.0, 4.5)]),
            "pos_err": rng.choice([0.01, 0.1]) if err else 0.0,
            "v_err": rng.choice([0.0, 0.05]) if err else 0.0,
        }

    def valid_setpoint(self) -> dict[str, Any]:
        rng = self.rng
        current = self.engine.current_waypoint
        names = [current, *PLAN_SUCCESSORS.get(current, [])]
        target = current if rng.random() < 0.7 else rng.choice(names)
        st = self.state
        x, y = relative(st["east"], st["north"], st["psi"], PLAN_WAYPOINTS[target])
        k = 2.0 * y / (x * x + y * y) if x * x + y * y > 0 else 0.0
        r = rng.random()
        if r < 0.2:
            k += rng.gauss(0.0, 1e-4)
        elif r < 0.3:
            k += rng.gauss(0.0, 0.05)
        a = rng.choice([rng.uniform(-PARAMS.B, PARAMS.A), PARAMS.A, -PARAMS.B, 0.0])
        if rng.random() < 0.1:
            a = rng.uniform(-5.0, 5.0)
        # Rule 4a: stamps strictly increase; mostly fresh and newer than the last one.
        stamp = max(self.last_stamp + 1, self.clock.wall_ns - rng.randrange(20_000_000))
        self.last_stamp = stamp
        if rng.random() < 0.1:  # stale, replayed or (rarely) from the future
            stamp = self.clock.wall_ns - rng.randrange(-25_000_000, 80_000_000)
        return {
            "vehicle": VEHICLE if rng.random() < 0.97 else "other",
            "seq": rng.randrange(2**40),
            "stamp_ns": stamp,
            "waypoint": target,
            "k": k,
            "a": a if rng.random() < 0.9 else round(a),
        }

    def expected(
        self, data: bytes, validate: Callable[[Any], dict[str, Any]]
    ) -> tuple[Tracker, dict[str, Any] | None, str]:
        """Our own reading of ``data``: its duplicate keys, the message a well-formed
        input must decode to (None where malformed) and why it is malformed."""
        tracker = Tracker()
        try:
            raw = (msgpack_untyped if self.encoding == "msgpack" else json_untyped)(data, tracker)
            return tracker, validate(raw), ""
        except Bad as error:
            return tracker, None, str(error)

    def records_of(self, handler: Callable[[Any], None], data: bytes, key: str) -> list[Any]:
        """The log's records that the bridge's ``handler`` writes for ``data`` on ``key``."""
        before = len(self.log.records)
        handler(FakeSample(data, key))
        return self.log.records[before:]

    @staticmethod
    def count_decoding(
        decoded: bool,
        expected: dict[str, Any] | None,
        why: str,
        tracker: Tracker,
        error: str,
        data: bytes,
        stats: Stats,
    ) -> None:
        """Findings where the bridge's decode and ours disagree (``error``: the bridge's)."""
        if decoded and expected is None:
            stats.mf_decoded += 1
            stats.finding("mf-decoded", why, data, malformed_tag(why))
        if not decoded and expected is not None:
            if tracker.duplicates:  # msgspec checks every occurrence, we the last
                stats.notes["duplicate keys rejected (an earlier value was bad)"] += 1
            else:
                stats.wf_rejected += 1
                stats.finding("wf-rejected", error, data)

    @staticmethod
    def count_accepted(
        expected: dict[str, Any] | None, why: str, data: bytes, stats: Stats
    ) -> bool:
        """Count an accepted input; False (a finding) where it was malformed."""
        stats.accepted += 1
        if expected is None:
            stats.malformed_accepted += 1
            stats.finding("malformed-accepted", why, data, malformed_tag(why))
            return False
        return True

    def step(self) -> None:
        # Rule 4a: the next valid stamp is newer than the newest the engine screened.
        self.last_stamp = max(self.last_stamp, self.engine._newest_setpoint_ns or 0)
        self.count += 1
        if self.count % self.epoch_length == 0:
            self.new_epoch()


class SetpointHarness(ZenohHarness):
    channel = "setpoint"

    def generate(self) -> bytes:
        self.step()
        return mix(self.rng, self.valid_setpoint(), self.encode)

    def run(self, data: bytes, stats: Stats) -> None:
        tracker, expected, why = self.expected(data, validate_setpoint)
        new = self.records_of(self.bridge._on_setpoint, data, "roverguard/rover1/setpoint")
        decisions = [r for t, r in new if t == DECISION_TOPIC]
        if len(decisions) != 1 or len(new) != 2 or sum(t == SETPOINT_TOPIC for t, _ in new) != 1:
            stats.record_errors += 1
            stats.finding("record", f"records {[t for t, _ in new]}", data)
            return
        rec = decisions[0]
        decoded = rec.kind == "setpoint"
        self.count_decoding(decoded, expected, why, tracker, str(rec.setpoint_error), data, stats)
        if tracker.duplicates and decoded:
            stats.notes["duplicate keys decoded (last wins)"] += 1
        if rec.outcome != "accepted":
            stats.rejection(
                rec.reasons[0] if rec.reasons else "",
                data,
                reasoned=bool(rec.reasons)
                and all(rec.reasons)
                and (decoded or bool(rec.setpoint_error)),
                evidence=repr(rec.reasons),
            )
            return
        if self.count_accepted(expected, why, data, stats):
            self.check_accepted(rec, expected, data, stats)

    def check_accepted(self, rec: Any, expected: dict[str, Any], data: bytes, stats: Stats) -> None:
        sp, rel, p, st = rec.setpoint, rec.relative, rec.params, rec.state
        problems = []
        if (sp.k, sp.a, sp.waypoint, sp.vehicle) != (
            expected["k"],
            expected["a"],
            expected["waypoint"],
            expected["vehicle"],
        ):
            problems.append("decoded setpoint differs from the input")
        if rec.command is None or (rec.command.k, rec.command.a) != (sp.k, sp.a):
            problems.append("command differs from the accepted setpoint")
        # Always the plan's current waypoint (the named one is only a hint for the
        # successor to take): the box checked and the command are the current one's.
        if rec.command is not None and rec.command.waypoint != rec.current_waypoint:
            problems.append("command for another waypoint than the current one")
        if sp.vehicle != VEHICLE:
            problems.append("other vehicle accepted")
        current = rec.current_waypoint
        if sp.waypoint != current and sp.waypoint not in PLAN_SUCCESSORS.get(current, []):
            problems.append("out-of-plan waypoint accepted")
        now = rec.decided_wall_ns
        if (
            not -self.config.max_clock_skew_s * 1e9
            <= now - sp.stamp_ns
            <= self.config.max_setpoint_age_s * 1e9
        ):
            problems.append("stale or future stamp accepted")
        if (
            st is None
            or rec.decided_mono_ns - rec.state_received_mono_ns > self.config.max_state_age_s * 1e9
        ):
            problems.append("no fresh state")
        else:
            wp = PLAN_WAYPOINTS.get(current)
            if wp is None:
                problems.append("unknown waypoint accepted")
            else:
                x, y = relative(st.east, st.north, st.psi, wp)
                scale = 1.0 + abs(wp["east"] - st.east) + abs(wp["north"] - st.north)
                if abs(x - rel.x) > 1e-9 * scale or abs(y - rel.y) > 1e-9 * scale:
                    problems.append(f"recorded relative ({rel.x}, {rel.y}) != ({x}, {y})")
                if (rel.vl, rel.vh, rel.v) != (wp["vl"], wp["vh"], st.v):
                    problems.append("recorded limits or speed differ")
                if rel.dxy < st.pos_err or rel.dv < st.v_err:
                    problems.append("box narrower than the sensing error")
        if problems:
            stats.other += 1
            stats.finding("accepted-wrong", "; ".join(problems), data)
        # A box split into parts was accepted on its parts (each checked whole).
        for box in rec.relative_parts or (rel,):
            failing = box_failure(box, sp.k, sp.a, p)
            if failing:
                stats.unsound_accepted += 1
                stats.finding("unsound-accepted", f"{failing} k={sp.k} a={sp.a}", data)
                return


class StateHarness(ZenohHarness):
    channel = "state"

    def generate(self) -> bytes:
        self.step()
        state = self.valid_state()
        stamp = max(self.last_stamp + 1, self.clock.wall_ns - self.rng.randrange(5_000_000))
        self.last_stamp = stamp
        if self.rng.random() < 0.1:
            stamp = self.clock.wall_ns - self.rng.randrange(-25_000_000, 5_000_000)
        state["stamp_ns"] = stamp
        if self.rng.random() < 0.3:
            del state["pos_err"], state["v_err"]
        return mix(self.rng, state, self.encode)

    def run(self, data: bytes, stats: Stats) -> None:
        tracker, expected, why = self.expected(data, validate_state)
        new = self.records_of(self.bridge._on_state, data, "roverguard/rover1/state")
        # One record; or, when the plant monitor failed a checked decision, the state's
        # record and the fallback decided for it (on_plant_failure = "fallback").
        reaction = (
            len(new) == 2
            and new[0][0] == STATE_TOPIC
            and new[1][0] == DECISION_TOPIC
            and new[0][1].plant is not None
            and not new[0][1].plant.ok
            and new[1][1].kind == "plant"
            and new[1][1].outcome == "rejected"
        )
        if not reaction and (len(new) != 1 or new[0][0] not in (STATE_TOPIC, REJECTED_TOPIC)):
            stats.record_errors += 1
            stats.finding("record", f"records {[t for t, _ in new]}", data)
            return
        topic, rec = new[0]
        decoded = topic == STATE_TOPIC
        self.count_decoding(
            decoded, expected, why, tracker, rec.error if not decoded else "", data, stats
        )
        if not decoded or rec.rejected is not None:
            reason = rec.error if not decoded else rec.rejected
            stats.rejection(
                "undecodable" if not decoded else reason,
                data,
                reasoned=bool(reason),
                evidence=repr(reason),
            )
            return
        if not self.count_accepted(expected, why, data, stats):
            return
        self.state = expected
        if rec.plant is not None and rec.plant.ok:
            rel, p = rec.relative, PARAMS
            values = [
                rel.x,
                rel.y,
                rel.v,
                rec.k,
                executed_acceleration(rec.a, max(0.0, rel.v - rel.dv), p.T - rec.t),
                rel.vl,
                rel.vh,
                p.A,
                p.B,
                p.T,
                p.eps,
                rec.t,
            ]
            if not plant_holds(values):
                stats.unsound_accepted += 1
                stats.finding("unsound-accepted", f"plant ok but exact PM false: {values}", data)


class PlanHarness(Harness):
    def __init__(self, rng: random.Random, file_format: str) -> None:
        super().__init__(rng)
        self.format = file_format
        self.path = f"plan-{file_format}"
        self.encode = encode_toml if file_format == "toml" else (lambda o: encode_json(o, rng))

    def generate(self) -> bytes:
        base = self.rng.choice([PLAN_DICT, PLAN_DICT, *EXTRA_PLANS])
        return mix(self.rng, json.loads(json.dumps(base)), self.encode)

    def run(self, data: bytes, stats: Stats) -> None:
        tracker = Tracker()
        try:
            raw = toml_untyped(data) if self.format == "toml" else json_untyped(data, tracker)
            expected: dict[str, Any] | None = validate_plan(raw)
            why = ""
        except Bad as error:
            expected, why = None, str(error)
        except RecursionError:
            expected, why = None, "validator: too deep"
        try:
            plan = plan_from_bytes(data, self.format)  # type: ignore[arg-type]
        except PlanError as error:
            stats.rejection(_plan_reason(str(error)), data, reasoned=bool(str(error)))
            if expected is not None:
                if tracker.duplicates:
                    stats.notes["duplicate keys rejected (an earlier value was bad)"] += 1
                else:
                    stats.wf_rejected += 1
                    stats.finding("wf-rejected", str(error)[:200], data)
            return
        stats.accepted += 1
        if expected is None:
            stats.malformed_accepted += 1
            stats.finding("malformed-accepted", why, data, malformed_tag(why))
            return
        if tracker.duplicates:
            stats.notes["duplicate keys accepted (last wins)"] += 1
        problems = []
        if not expected["ids"] <= set(plan.waypoints):
            problems.append("authored waypoint missing")
        for segment in plan.segments:
            gx, _gy = segment.goal_relative()
            if not gx > 0.0:
                problems.append(f"piece {segment.from_id}->{segment.to_id} x={gx}")
        for wp in plan.waypoints.values():
            if not (0.0 <= wp.vl < wp.vh and math.isfinite(wp.east) and math.isfinite(wp.north)):
                problems.append(f"waypoint {wp.id} limits or position")
        if problems:
            stats.other += 1
            stats.finding("accepted-wrong", "; ".join(problems[:3]), data)


def _plan_reason(message: str) -> str:
    reason = message.split(": ", 2)[-1]
    reason = re.sub(r"'[^']*'|`[^`]*`|[-+]?\d[\d.e+-]*", "_", reason)
    return reason[:60]


class ConfigHarness(Harness):
    path = "config-toml"

    def __init__(self, rng: random.Random) -> None:
        super().__init__(rng)
        self.dir = tempfile.TemporaryDirectory(prefix="roverguard-fuzz-")
        self.file = Path(self.dir.name) / "gateway.toml"

    def generate(self) -> bytes:
        base = json.loads(json.dumps(CONFIG_DICT))
        for section in ("log", "zenoh", "mavlink"):
            if self.rng.random() < 0.25:
                del base[section]
        return mix(self.rng, base, encode_toml)

    def run(self, data: bytes, stats: Stats) -> None:
        from roverguard.gateway.service import ConfigError, load_config

        try:
            expected: bool = True
            validate_config(toml_untyped(data))
            why = ""
        except Bad as error:
            expected, why = False, str(error)
        except RecursionError:
            expected, why = False, "validator: too deep"
        self.file.write_bytes(data)
        try:
            config = load_config(self.file)
        except ConfigError as error:
            stats.rejection(_plan_reason(str(error)), data, reasoned=bool(str(error)))
            if expected:
                stats.wf_rejected += 1
                stats.finding("wf-rejected", str(error)[:200], data)
            return
        stats.accepted += 1
        if not expected:
            stats.malformed_accepted += 1
            stats.finding("malformed-accepted", why, data, malformed_tag(why))
            return
        try:  # what build() computes from an accepted config before opening anything
            int(config.log.rotate_mib * 2**20)
        except (OverflowError, ValueError) as error:
            stats.other += 1
            stats.finding("accepted-wrong", f"build would fail: {error!r}", data)


class CheckHarness(Harness):
    path = "check"

    def valid_line(self) -> dict[str, Any]:
        rng = self.rng
        A, B = rng.choice([1.0, rng.uniform(0.1, 5.0)]), rng.choice([2.0, rng.uniform(0.1, 5.0)])
        T, eps = (
            rng.choice([0.1, rng.uniform(0.01, 1.0)]),
            rng.choice([0.5, rng.uniform(0.01, 2.0)]),
        )
        x = rng.choice([rng.uniform(0.1, 50.0), eps, 2 * eps])
        y = rng.choice([0.0, rng.uniform(-1.0, 1.0) * eps, rng.uniform(-5.0, 5.0)])
        vl = rng.choice([0.0, rng.uniform(0.0, 3.0)])
        vh = vl + max(A, B) * T * rng.choice([1.0, 1.5, 3.0, 0.99])
        v = rng.choice([0.0, vl, vh, rng.uniform(0.0, 6.0)])
        k = 2.0 * y / (x * x + y * y) + rng.choice([0.0, 0.0, rng.gauss(0.0, 0.01)])
        a = rng.choice([A, -B, 0.0, rng.uniform(-B, A), rng.uniform(-10.0, 10.0)])
        line: dict[str, Any] = {
            "kind": "ctrl",
            "params": {"A": A, "B": B, "T": T, "eps": eps},
            "v": v,
            "waypoint": {"x": x, "y": y, "vl": vl, "vh": vh},
            "k": k,
            "a": a,
        }
        if rng.random() < 0.3:
            line["kind"] = "plant"
            line["t"] = rng.choice([0.0, T, rng.uniform(0.0, T), rng.uniform(-1.0, 2.0)])
        return line

    def generate(self) -> bytes:
        return mix(self.rng, self.valid_line(), lambda o: encode_json(o, self.rng))

    def run(self, data: bytes, stats: Stats) -> None:
        from roverguard.gateway.check import check_line
        from roverguard.schemas.check import CheckError

        tracker = Tracker()
        try:
            expected: dict[str, Any] | None = validate_check(json_untyped(data, tracker))
            why = ""
        except Bad as error:
            expected, why = None, str(error)
        admissible = self.rng.random() < 0.2
        reply = check_line(data, admissible=admissible)
        if isinstance(reply, CheckError):
            stats.rejection(
                "malformed", data, reasoned=bool(reply.error) and not reply.ok, evidence=repr(reply)
            )
            if expected is not None:
                if tracker.duplicates:
                    stats.notes["duplicate keys rejected (an earlier value was bad)"] += 1
                else:
                    stats.wf_rejected += 1
                    stats.finding("wf-rejected", reply.error[:200], data)
            return
        if expected is None:
            stats.mf_decoded += 1
            stats.finding("mf-decoded", why, data, malformed_tag(why))
            if reply.ok:
                stats.malformed_accepted += 1
                stats.finding("malformed-accepted", why, data, malformed_tag(why))
            return
        p, wp = expected["params"], expected["wp"]
        base = [wp["x"], wp["y"], expected["v"], expected["k"], expected["a"], wp["vl"], wp["vh"]]
        params = [p["A"], p["B"], p["T"], p["eps"]]
        if expected["kind"] == "ctrl":
            exact = ctrl_holds([*base, *params])
        else:
            exact = plant_holds([*base, *params, expected["t"]])
        if reply.ok:
            stats.accepted += 1
            if not exact:
                stats.unsound_accepted += 1
                stats.finding("unsound-accepted", "ok but the exact formula is false", data)
        else:
            stats.rejection(
                "monitor",
                data,
                reasoned=bool(reply.failed),
                evidence="not ok with no failed clause",
            )
            if exact:
                stats.other += 1
                stats.finding("exact-mismatch", f"rejected but exact holds: {reply.failed}", data)
        if (
            admissible
            and expected["kind"] == "ctrl"
            and reply.projected not in (None, msgspec.UNSET)
        ):
            # project() answers Go for the given k: the projected a must satisfy the full
            # monitor whenever Feas (a-independent) holds.
            projected = float(reply.projected)  # type: ignore[arg-type]
            values = [*base[:4], projected, *base[5:], *params]
            feas = all(_CTRL_EXACT(values)[0][i] for i in FEAS_CLAUSES)
            if feas and not ctrl_holds(values):
                stats.unsound_accepted += 1
                stats.finding("unsound-accepted", f"projected a={projected} fails Go", data)


class MavlinkHarness(Harness):
    """MAVLink frames (controller and vehicle side) through pymavlink's parser into the
    bridge's handlers, with a real Gateway + Engine (system clock: the bridge stamps
    setpoints with time.time_ns()).

    The vehicle side is a flight controller with its own boot clock: each epoch starts
    with the bridge's TIMESYNC request answered as ArduPilot does (tc1 = boot time in
    us x 1000, ts1 echoed), and its states carry that clock's ``time_boot_ms`` (the
    bridge passes no state on before a TIMESYNC answer). The engine checks with the
    bridge's speed cap (``speed_cap_mps = wp_speed``, as the service requires).

    Every SET_POSITION_TARGET_LOCAL_NED the bridge sends is checked against the command
    in force (schemas/messages.py Command; adapters/mavlink_bridge.py "Gateway ->
    vehicle"): BODY_NED, mask 1479, forward speed = the profile max(0, v_basis + a (t -
    decided_ns)) at t = the send time + command_lead_s, capped at wp_speed, yaw rate -k
    v_sensed (the last LOCAL_POSITION_NED's |(vx, vy)|, or the speed sent if none);
    after the command's expiry, the stop (0, 0). The send time is only known to lie
    between the clock readings around the handler call; re-sent frames are expected."""

    path = "mavlink"
    VEHICLE_SYSID = 1
    WP_SPEED = 5.0  # the plan's highest vh: the cap rarely binds, accepted ones exist
    # Written out here on purpose, not imported from the bridge: the oracle's own list of
    # what may pass unchecked, so a message added to the bridge's relay list is a finding.
    # fmt: off
    HARMLESS = frozenset([
        "HEARTBEAT", "PING", "TIMESYNC", "SYSTEM_TIME", "RADIO_STATUS", "STATUSTEXT",
        "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST",
        "PARAM_EXT_REQUEST_READ", "PARAM_EXT_REQUEST_LIST",
        "REQUEST_DATA_STREAM", "AUTOPILOT_VERSION_REQUEST", "COMMAND_ACK", "COMMAND_CANCEL",
        "MISSION_REQUEST_LIST", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK",
        "LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END",
    ])
    # fmt: on
    SAFE_COMMANDS = frozenset({400, 185, 410, 510, 511, 512, 519, 520, 528})
    MODES = frozenset({4, 15, 6 << 16})

    def __init__(self, rng: random.Random) -> None:
        super().__init__(rng)
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2
        from roverguard.adapters.mavlink_bridge import MavlinkBridge, _Writer
        from roverguard.schemas.mavlink import MavlinkConfig

        self.m = mavlink2
        self.writer_type = _Writer
        self.config = MavlinkConfig(
            controller="udpin:127.0.0.1:14540",
            vehicle="udpout:127.0.0.1:14557",
            wp_speed=self.WP_SPEED,
        )
        self.bridge_type = MavlinkBridge
        self.count = 0
        self.senders = {
            sysid: mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=comp)
            for sysid, comp in ((255, 190), (1, 1), (2, 1), (7, 0))
        }
        self.new_epoch()

    def new_epoch(self) -> None:
        from roverguard.gateway.runtime import system_clock

        rng = self.rng
        policy = rng.choice(["brake", "project"])
        self.engine = Engine(
            EngineConfig(
                vehicle=VEHICLE,
                params=PARAMS,
                fallback_policy=policy,  # type: ignore[arg-type]
                speed_cap_mps=self.config.wp_speed,
            ),
            PLAN,
        )
        self.log = FakeLog()
        self.gateway = Gateway(self.engine, log=self.log, clock=system_clock)
        if "engine" in inspect.signature(self.bridge_type).parameters:
            bridge = self.bridge_type(self.config, self.engine.config)
        else:  # the bridge's first version
            bridge = self.bridge_type(self.config, PARAMS, vehicle_id=VEHICLE)
        self.to_vehicle: list[bytes] = []
        self.to_controller: list[bytes] = []
        # Links that send into lists and have nothing waiting to be read (the campaign
        # hands frames to the handlers itself).
        bridge._vehicle = SimpleNamespace(write=self.to_vehicle.append, recv=lambda: b"")
        bridge._controller = SimpleNamespace(write=self.to_controller.append, recv=lambda: b"")
        bridge._port = self.gateway
        bridge._vehicle_system_id = self.VEHICLE_SYSID
        bridge._gateway_mav = self.m.MAVLink(
            self.writer_type(bridge._vehicle), srcSystem=240, srcComponent=191
        )
        self.gateway.attach(bridge)
        self.bridge = bridge
        self.parser = self.m.MAVLink(None)
        self.parser.robust_parsing = True
        # The vehicle booted a while ago (some epochs past time_boot_ms's uint32 wrap).
        up_ms = rng.choice([rng.randrange(1, 10**6), rng.randrange(2**32 - 10**5, 2**32 + 10**5)])
        self.boot0_ns = time.monotonic_ns() - up_ms * 1_000_000
        self.timesync()
        self.feed_state()

    def vehicle_boot_ms(self) -> int:
        return ((time.monotonic_ns() - self.boot0_ns) // 1_000_000) % 2**32

    def timesync(self) -> None:
        """The bridge's TIMESYNC request answered by the vehicle (ArduPilot's
        handle_timesync: tc1 = its boot time in us x 1000, ts1 echoed)."""
        bridge = self.bridge
        before = len(self.to_vehicle)
        bridge._send_timesync(time.monotonic_ns())
        requests = [self.parser.decode(bytearray(b)) for b in self.to_vehicle[before:]]
        del self.to_vehicle[before:]
        for request in requests:
            if request.get_type() == "TIMESYNC" and request.tc1 == 0:
                tc1 = (time.monotonic_ns() - self.boot0_ns) // 1000 * 1000
                answer = self.m.MAVLink_timesync_message(tc1, request.ts1)
                frame = answer.pack(self.senders[self.VEHICLE_SYSID])
                bridge._on_vehicle_message(self.parser.decode(bytearray(frame)))
        if bridge._clock.estimate is None:
            raise RuntimeError("fuzz harness: the bridge took no TIMESYNC answer")

    def feed_state(self) -> None:
        rng = self.rng
        self.state = {
            "vehicle": VEHICLE,
            "seq": self.count,
            "stamp_ns": time.time_ns(),
            "east": rng.uniform(0.0, 28.0),
            "north": rng.uniform(-0.3, 0.3),
            "psi": rng.uniform(-0.03, 0.03),
            "v": rng.choice([0.0, rng.uniform(0.0, 4.5)]),
        }
        self.gateway.on_state(StateSample(**self.state), transport="fuzz")

    def valid_message(self) -> Any:
        rng, m, st = self.rng, self.m, self.state
        x, y = relative(
            st["east"], st["north"], st["psi"], PLAN_WAYPOINTS[self.engine.current_waypoint]
        )
        k = 2.0 * y / (x * x + y * y) + rng.choice([0.0, 0.0, rng.gauss(0.0, 1e-3)])
        a = rng.uniform(-PARAMS.B, PARAMS.A)
        v_cmd = max(0.0, st["v"] + a * PARAMS.T)
        r = rng.random()
        target = rng.choice([1, 1, 1, 0, 2])
        if r < 0.45:
            frame = rng.choice([8, 8, 9, 1, 7, 12])
            yaw = math.pi / 2 - st["psi"]
            vx, vy = (
                (v_cmd, 0.0) if frame in (8, 9) else (v_cmd * math.cos(yaw), v_cmd * math.sin(yaw))
            )
            mask = rng.choice([1511, 1511, 1479, 3559, 2535, rng.randrange(4096)])
            return m.MAVLink_set_position_target_local_ned_message(
                self.count, target, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, 0.0, -k * v_cmd
            )
        if r < 0.6:
            thrust = v_cmd / self.config.wp_speed
            mask = rng.choice([163, 163, 35, 128 | 35, 64 | 35, rng.randrange(256)])
            return m.MAVLink_set_attitude_target_message(
                self.count, target, 1, mask, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, -k * v_cmd, thrust
            )
        if r < 0.7:
            command = rng.choice([400, 176, 185, 16, 178, 183, 512, 31000, rng.randrange(65536)])
            params = [
                rng.choice([1.0, 0.0, 129.0]),
                float(rng.choice([4, 15, 10, 393216])),
                0,
                0,
                0,
                0,
                0,
            ]
            return m.MAVLink_command_long_message(target, 1, command, 0, *params)
        if r < 0.75:
            return m.MAVLink_set_mode_message(target, 1, rng.choice([4, 15, 3, 10, 393216]))
        if r < 0.8:
            return m.MAVLink_manual_control_message(target, 500, 0, 500, 0, 0)
        if r < 0.85:
            return m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
        if r < 0.9:
            return m.MAVLink_rc_channels_override_message(target, 1, *([1500] * 8))
        # vehicle side: state, measured now by the vehicle's clock (or a little earlier)
        boot = (self.vehicle_boot_ms() - rng.choice([0, 0, 0, rng.randrange(300)])) % 2**32
        if rng.random() < 0.5:
            return m.MAVLink_attitude_message(boot, 0.0, 0.0, math.pi / 2 - st["psi"], 0, 0, 0)
        return m.MAVLink_local_position_ned_message(
            boot, st["north"], st["east"], 0.0, st["v"], 0.0, 0.0
        )

    def generate(self) -> bytes:
        rng = self.rng
        self.count += 1
        if self.count % 500 == 0:
            self.new_epoch()
        elif self.count % 20 == 0:
            self.feed_state()
        msg = self.valid_message()
        if rng.random() < 0.6:  # field-level mutation, re-packed with a valid CRC
            names = [n for n in msg.get_fieldnames() if n not in ("time_boot_ms",)]
            for _ in range(rng.randint(1, 3)):
                name = rng.choice(names)
                old = getattr(msg, name)
                if isinstance(old, float):
                    choices = [*SPECIAL_FLOATS, *FLOAT32_EXTREMES, old * 10, -old]
                    setattr(msg, name, rng.choice(choices))
                elif isinstance(old, int):
                    setattr(
                        msg,
                        name,
                        rng.choice([0, 1, 255, 65535, 2**32 - 1, old ^ (1 << rng.randrange(16))]),
                    )
                elif isinstance(old, list) and old and isinstance(old[0], float):
                    setattr(msg, name, [rng.choice(SPECIAL_FLOATS) for _ in old])
        vehicle_side = msg.get_type() in ("ATTITUDE", "LOCAL_POSITION_NED")
        sender = self.senders[1 if vehicle_side else rng.choice([255, 255, 255, 2, 7])]
        try:
            frame = msg.pack(sender)
        except Exception:
            frame = random_bytes(rng)
        r = rng.random()
        prefix = b"V" if vehicle_side else b"C"
        if r < 0.12:
            frame = mutate_bytes(frame, rng)
        elif r < 0.17:
            frame = random_bytes(rng)
        elif r < 0.22:
            frame = frame + frame[: rng.randrange(len(frame) + 1)]
        return prefix + frame

    def run(self, data: bytes, stats: Stats) -> None:
        side, frame = data[:1], data[1:]
        try:
            messages = self.parser.parse_buffer(frame) or []
        except Exception as error:
            # mavutil's recv_match raises this into the bridge's _receive, which catches
            # only OSError and ValueError: the receive thread would die.
            if not isinstance(error, (OSError, ValueError)):
                stats.crashes += 1
                stats.finding("crash", f"parser {error!r}", data, type(error).__name__)
            stats.rejection("unparsable", data)
            return
        if not messages:
            stats.rejection("incomplete frame", data)
            return
        for msg in messages:
            if side == b"V":
                self.vehicle_message(msg, data, stats)
            else:
                self.controller_message(msg, data, stats)

    def handled(
        self, handler: Callable[[Any], None], side: str, msg: Any, data: bytes, stats: Stats
    ) -> tuple[int, int, list[Any], list[bytes]] | None:
        """``msg`` through the bridge's ``handler`` for the ``side``: the monotonic time
        before and after, the records written and the frames sent to the vehicle; None
        (a crash finding) where the handler raised."""
        before_records, before_sent = len(self.log.records), len(self.to_vehicle)
        t0 = time.monotonic_ns()
        try:
            handler(msg)
        except Exception as error:
            stats.crashes += 1
            stats.finding("crash", f"{side} side {error!r}", data, type(error).__name__)
            return None
        t1 = time.monotonic_ns()
        return t0, t1, self.log.records[before_records:], self.to_vehicle[before_sent:]

    def vehicle_message(self, msg: Any, data: bytes, stats: Stats) -> None:
        in_force = self.bridge._in_force
        handled = self.handled(self.bridge._on_vehicle_message, "vehicle", msg, data, stats)
        if handled is None:
            return
        t0, t1, new, sent = handled
        # A state read re-sends the command in force (or, after a plant-monitor
        # reaction in on_state, the new one): each frame as one of them executes now.
        commands = [c for c in (in_force, self.bridge._in_force) if c is not None]
        why = self.frames_problem(sent, commands, t0, t1, None)
        if why:
            stats.other += 1
            stats.finding("sent-wrong", f"vehicle {msg.get_type()}: {why}", data)
        if any(t == STATE_TOPIC for t, _ in new):
            stats.accepted += 1
            for t, rec in new:
                if t == STATE_TOPIC:
                    s = rec.sample
                    if not all(map(math.isfinite, (s.east, s.north, s.psi, s.v))) or s.v < 0:
                        stats.malformed_accepted += 1
                        stats.finding("malformed-accepted", f"state {s}", data)
        else:
            stats.rejection(f"vehicle {msg.get_type()}", data)

    def controller_message(self, msg: Any, data: bytes, stats: Stats) -> None:
        handled = self.handled(self.bridge._on_controller_message, "controller", msg, data, stats)
        if handled is None:
            return
        t0, t1, new, sent = handled
        decisions = [r for t, r in new if t == DECISION_TOPIC]
        rejected = [r for t, r in new if t == REJECTED_TOPIC]
        name = msg.get_type()
        if len(decisions) + len(rejected) + (1 if not new and sent else 0) != 1:
            stats.record_errors += 1
            stats.finding(
                "record", f"{name}: records {[t for t, _ in new]} writes {len(sent)}", data
            )
            return
        if rejected:
            stats.rejected += 1
            stats.reasons["filtered"] += 1
            if not rejected[0].error or sent:
                stats.record_errors += 1
                stats.finding("record", f"{name}: filtered but sent or no reason", data)
            return
        if not decisions:  # relayed unchanged
            stats.accepted += 1
            stats.notes[f"relayed {name}"] += 0
            if not self.harmless(msg):
                stats.malformed_accepted += 1
                stats.finding("malformed-accepted", f"relayed {name} {msg}", data, name)
            elif sent[0] != bytes(msg.get_msgbuf()):
                stats.other += 1
                stats.finding("accepted-wrong", "relayed bytes differ", data)
            return
        rec = decisions[0]
        c = rec.command
        if c is not None:
            # The decision's command is executed as decided; a setpoint's first frame
            # echoes its time_boot_ms (the vehicle side correlates by it).
            echo = None if rec.setpoint is None else int(msg.time_boot_ms)
            why = self.frames_problem(sent, [c], t0, t1, echo)
            if why:
                stats.other += 1
                stats.finding("sent-wrong", f"{rec.outcome} {name}: {why} for {c}", data)
        if rec.outcome != "accepted":
            stats.rejected += 1
            stats.reasons[rec.reasons[0] if rec.reasons else ""] += 1
            if (
                not rec.reasons
                or not all(rec.reasons)
                or (rec.kind == "malformed" and not rec.setpoint_error)
            ):
                stats.record_errors += 1
                stats.finding("empty-reason", repr(rec.reasons), data)
            return
        stats.accepted += 1
        why = self.setpoint_problem(msg)
        if why:
            stats.malformed_accepted += 1
            stats.finding("malformed-accepted", f"{why}: {msg}", data, name)
            return
        sp, rel, p = rec.setpoint, rec.relative, rec.params
        # The command as executed is the one checked: the setpoint's k, its a (reduced
        # only where the speed cap would cut the profile short: docs/model.md "Plant").
        if c is None or c.k != sp.k or not c.a <= sp.a:
            stats.other += 1
            stats.finding("accepted-wrong", f"command {c} for setpoint {sp}", data)
            return
        for box in rec.relative_parts or (rel,):  # a split box: accepted on its parts
            failing = box_failure(box, c.k, c.a, p)
            if failing:
                stats.unsound_accepted += 1
                stats.finding("unsound-accepted", f"{failing} k={c.k} a={c.a}", data)
                break

    def frames_problem(
        self, sent: list[bytes], commands: list[Any], t0: int, t1: int, echo: int | None
    ) -> str:
        """Why the SET_POSITION_TARGET_LOCAL_NED frames in ``sent`` (sent between the
        monotonic readings t0 and t1) are not each one of ``commands`` as the bridge
        must execute it then (class docstring); "" if they are. ``echo``: the
        time_boot_ms the first frame must carry (a setpoint's command), and at least
        one frame is due."""
        frames = [self.parser.decode(bytearray(b)) for b in sent]
        frames = [f for f in frames if f.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        if echo is not None:
            if not frames:
                return "no frame sent for the decision"
            if frames[0].time_boot_ms != echo % 2**32:
                return f"first frame time_boot_ms {frames[0].time_boot_ms}, not {echo}"
        cap = self.config.wp_speed
        lead = round(self.config.command_lead_s * 1e9)
        v_sensed = self.bridge._v_sensed
        v_sensed_ns = self.bridge._v_sensed_ns
        for f in frames:
            if (f.coordinate_frame, f.type_mask, f.vy, f.vz) != (8, 1479, 0.0, 0.0):
                return f"frame {f.coordinate_frame} mask {f.type_mask} vy {f.vy} vz {f.vz}"
            if not any(
                self.executes(f, c, t0, t1, lead, cap, v_sensed, v_sensed_ns) for c in commands
            ):
                return f"{f} is no command in force as executed"
        return ""

    @staticmethod
    def executes(
        f: Any,
        c: Any,
        t0: int,
        t1: int,
        lead: int,
        cap: float,
        v_sensed: float | None,
        v_sensed_ns: int | None = None,
    ) -> bool:
        """Whether frame ``f``, sent at some time in [t0, t1], is command ``c`` as the
        bridge executes it then: the stop once expired, else the profile at send + lead
        (capped) with yaw rate -k v_est, v_est = v_sensed carried to the send at c's a
        from its measurement time (never below 0, never above the cap unless read so)."""
        if t1 >= c.valid_until_ns and f.vx == 0.0 and f.yaw_rate == 0.0:
            return True  # expired (at or after the send): the stop
        if t0 >= c.valid_until_ns:
            return False  # expired before the call: only the stop may go out

        def profile(t: int) -> float:
            return min(cap, max(0.0, c.v_basis + c.a * max(0, t - c.decided_ns) / 1e9))

        lo, hi = sorted((profile(t0 + lead), profile(t1 + lead)))
        slack = 1e-6 * (1.0 + hi)  # float32 on the wire
        if not lo - slack <= f.vx <= hi + slack:
            return False
        if v_sensed is None:
            turns = [f.vx]
        elif v_sensed_ns is None:
            turns = [max(0.0, v_sensed)]
        else:
            top = max(v_sensed, cap)
            turns = [
                min(max(0.0, v_sensed + c.a * max(0, t - v_sensed_ns) / 1e9), top) for t in (t0, t1)
            ]
        rates = sorted(-c.k * turn for turn in turns)
        slack = 1e-6 * (1.0 + max(abs(r) for r in rates))
        return rates[0] - slack <= f.yaw_rate <= rates[-1] + slack

    def harmless(self, msg: Any) -> bool:
        name = msg.get_type()
        if name in self.HARMLESS:
            return True
        if name == "SET_MODE":
            return msg.custom_mode in self.MODES
        if name in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.command == 176:
                return (
                    math.isfinite(msg.param1)
                    and int(msg.param1) & 1 == 1
                    and math.isfinite(msg.param2)
                    and int(msg.param2) in self.MODES
                )
            return msg.command in self.SAFE_COMMANDS
        return False

    def setpoint_problem(self, msg: Any) -> str:
        name = msg.get_type()
        target = getattr(msg, "target_system", None)
        if target not in (0, self.VEHICLE_SYSID):
            return "another system's setpoint"
        if name == "SET_POSITION_TARGET_LOCAL_NED":
            mask = msg.type_mask
            # A ground vehicle reads x|y, vx|vy, ax|ay (ArduPilot Rover): z, vz, az and
            # the force flag are ignored whatever their bits (adapters/mavlink_mapping.py).
            if mask & 3 != 3 or mask & 192 != 192 or mask & 24:
                return "type_mask"
            if not mask & 1024 and not mask & 2048:
                return "yaw and yaw rate"
            if msg.coordinate_frame not in (1, 7, 8, 9):
                return "frame"
            used = (
                [msg.vx, msg.vy]
                + ([msg.yaw] if not mask & 1024 else [])
                + ([msg.yaw_rate] if not mask & 2048 else [])
            )
            return "" if all(map(math.isfinite, used)) else "non-finite"
        if name == "SET_ATTITUDE_TARGET":
            mask = msg.type_mask
            if mask & 64 or not math.isfinite(msg.thrust):
                return "thrust"
            if not mask & 4:
                return "" if math.isfinite(msg.body_yaw_rate) else "non-finite"
            if mask & 128:
                return "no yaw"
            return "" if all(map(math.isfinite, msg.q)) else "non-finite"
        return f"{name} is not a setpoint"


def make_harness(path: str, rng: random.Random) -> Harness:
    if path.startswith("setpoint-"):
        return SetpointHarness(rng, path.split("-")[1])
    if path.startswith("state-"):
        return StateHarness(rng, path.split("-")[1])
    if path.startswith("plan-"):
        return PlanHarness(rng, path.split("-")[1])
    if path == "config-toml":
        return ConfigHarness(rng)
    if path == "check":
        return CheckHarness(rng)
    if path == "mavlink":
        return MavlinkHarness(rng)
    raise ValueError(f"unknown path {path!r}; known: {', '.join(PATHS)}")


# ---------------------------------------------------------------------------------------
# The campaign.
def feed(harness: Harness, data: bytes, stats: Stats) -> None:
    """One input through one path, timed; any exception escaping is a crash."""
    started = time.perf_counter()
    try:
        harness.run(data, stats)
    except Exception as error:
        stats.crashes += 1
        where = _where(error)
        stats.finding("crash", f"{error!r} at {where}", data, type(error).__name__)
    elapsed = time.perf_counter() - started
    stats.inputs += 1
    stats.cpu_s += elapsed
    stats.max_time_s = max(stats.max_time_s, elapsed)
    if elapsed > HANG_S:
        stats.hangs += 1
        stats.finding("hang", f"{elapsed:.2f} s", data)


def _where(error: BaseException) -> str:
    tb = error.__traceback__
    last = None
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if (name.startswith(_ROOT) and name != __file__) or "msgspec" in name or "tomllib" in name:
            last = tb
        tb = tb.tb_next
    if last is None:
        return "?"
    code = last.tb_frame.f_code
    return f"{Path(code.co_filename).name}:{last.tb_lineno} {code.co_name}"


_ROOT = str(Path(__file__).resolve().parents[1])


def run_chunk(task: tuple[str, int, int, int]) -> Stats:
    """``count`` inputs of ``path``, chunk ``index`` of the campaign with ``seed``."""
    path, seed, index, count = task
    rng = random.Random(f"{seed}/{path}/{index}")
    harness = make_harness(path, rng)
    stats = Stats(path)
    for _ in range(count):
        try:
            data = harness.generate()
        except RecursionError:  # a generator limit, not a finding: raw bytes instead
            stats.notes["generator recursion (raw bytes used)"] += 1
            data = random_bytes(rng)
        feed(harness, data, stats)
    return stats


def campaign(
    n: int, paths: list[str], seed: int, jobs: int = 1, chunk: int = 10_000
) -> tuple[dict[str, Stats], float]:
    tasks = []
    for path in paths:
        for index, start in enumerate(range(0, n, chunk)):
            tasks.append((path, seed, index, min(chunk, n - start)))
    results = {path: Stats(path) for path in paths}
    started = time.perf_counter()
    if jobs <= 1:
        for task in tasks:
            results[task[0]].merge(run_chunk(task))
    else:
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            for stats in pool.imap_unordered(run_chunk, tasks):
                results[stats.path].merge(stats)
    return results, time.perf_counter() - started


def table(results: dict[str, Stats], wall_s: float, jobs: int) -> str:
    head = (
        f"{'path':17} {'inputs':>9} {'rate/s':>8} {'accept':>7} {'reject':>8} {'crash':>6} "
        f"{'hang':>5} {'malf-acc':>8} {'unsound':>7} {'wf-rej':>7} {'mf-dec':>7} {'rec-err':>7} "
        f"{'other':>6} {'max ms':>7}"
    )
    lines = [head, "-" * len(head)]
    for s in results.values():
        rate = s.inputs / s.cpu_s * 1.0 if s.cpu_s else 0.0
        lines.append(
            f"{s.path:17} {s.inputs:9d} {rate:8.0f} {s.accepted:7d} {s.rejected:8d} "
            f"{s.crashes:6d} {s.hangs:5d} {s.malformed_accepted:8d} {s.unsound_accepted:7d} "
            f"{s.wf_rejected:7d} {s.mf_decoded:7d} {s.record_errors:7d} {s.other:6d} "
            f"{s.max_time_s * 1e3:7.1f}"
        )
    total = sum(s.inputs for s in results.values())
    lines.append(
        f"total {total} inputs in {wall_s:.1f} s wall on {jobs} process(es) "
        f"({total / wall_s if wall_s else 0:.0f}/s); rate/s is per core"
    )
    return "\n".join(lines)


def report(results: dict[str, Stats]) -> str:
    lines = []
    for s in results.values():
        top = ", ".join(f"{r} {n}" for r, n in s.reasons.most_common(6))
        lines.append(f"[{s.path}] rejection reasons: {top}")
        for note, count in s.notes.items():
            if count:
                lines.append(f"[{s.path}] note: {note}: {count}")
        for signature, count in sorted(s.signatures.items()):
            known = KNOWN_BUGS.get(signature)
            label = f"KNOWN: {known}" if known else "NEW"
            lines.append(f"[{s.path}] {signature}: {count} ({label})")
            for example in s.findings.get(signature, []):
                lines.append(f"    e.g. {example}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.fuzz", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--n", type=int, default=10**6, help="inputs per path (default 10^6)")
    parser.add_argument("--paths", nargs="+", default=None, help=f"of: {' '.join(PATHS)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--chunk", type=int, default=10_000, help="inputs per work unit")
    args = parser.parse_args(argv)
    paths = args.paths or list(PATHS)
    for path in paths:
        if path not in PATHS:
            parser.error(f"unknown path {path!r}")
    results, wall = campaign(args.n, paths, args.seed, args.jobs, min(args.chunk, max(1, args.n)))
    print(table(results, wall, args.jobs))
    print(report(results))
    unknown = {sig: n for s in results.values() for sig, n in s.unknown_findings().items()}
    return 1 if unknown else 0


if __name__ == "__main__":
    sys.exit(main())

"""``roverguard check``: one reply per line, in order; malformed lines never ok."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from roverguard.gateway.check import CheckStats, check_line, run_check
from roverguard.monitor.checks import check_go
from roverguard.monitor.evaluate import compile_exact
from roverguard.monitor.model import CTRL_MONITOR

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "deploy" / "examples" / "check.jsonl"
EXACT_CTRL = compile_exact(CTRL_MONITOR)
GOOD = {
    "kind": "ctrl",
    "params": {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0},
    "v": 4.0,
    "waypoint": {"x": 12.0, "y": 0.5, "vl": 2.0, "vh": 6.0},
    "k": 0.01,
    "a": 0.5,
}


def _run(*args: str, stdin: bytes | None = None) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(
        [sys.executable, "-m", "roverguard.gateway.cli", "check", *args],
        input=stdin,
        capture_output=True,
        timeout=60,
    )


def test_example_file() -> None:
    result = _run(str(EXAMPLE))
    assert result.returncode == 0, result.stderr
    replies = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["ok"] for r in replies] == [True, False, False, True, False]
    assert replies[1]["failed"] == ["Go.upper"]
    assert replies[2]["failed"] == ["Ann"]
    assert replies[4]["failed"] == ["PM.time"]
    assert set(replies[0]["margins"]) >= {"Ann.band", "Go.upper.dist", "Go.lower.dist"}


def test_malformed_lines_get_errors_and_exit_1() -> None:
    bad_a = dict(GOOD, params={"A": -1.0, "B": 1.5, "T": 0.1, "eps": 1.0})
    lines = [
        json.dumps(GOOD),
        "not json",
        json.dumps({"kind": "ctrl"}),
        json.dumps(bad_a),
        json.dumps(dict(GOOD, v=-1.0)),
        json.dumps(dict(GOOD, a="fast")),
        json.dumps(dict(GOOD, extra=1)),
        json.dumps(GOOD).replace('"x": 12.0', '"x": 1e999'),
        json.dumps(dict(GOOD, kind="plant")),  # plant without t
        "",
        json.dumps(GOOD),
    ]
    result = _run("-", stdin=("\n".join(lines) + "\n").encode())
    assert result.returncode == 1
    replies = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(replies) == len(lines)
    assert replies[0]["ok"] and replies[-1]["ok"]
    errors = [r.get("error", "") for r in replies[1:-1]]
    assert all(r["ok"] is False for r in replies[1:-1])
    assert errors[0].startswith("line 2: JSON is malformed")
    assert "missing required field `params`" in errors[1]
    assert "`$.params.A`" in errors[2]
    assert "`$.v`" in errors[3]
    assert "Expected `float`, got `str` - at `$.a`" in errors[4]
    assert "unknown field `extra`" in errors[5]
    assert "`$.waypoint.x`" in errors[6]
    assert "`t`" in errors[7]
    assert errors[8] == "line 10: empty line: expected a JSON object"


def test_missing_file_is_a_clear_error() -> None:
    result = _run("/nonexistent/checks.jsonl")
    assert result.returncode == 2
    assert b"cannot open /nonexistent/checks.jsonl" in result.stderr


def test_admissible_and_projected() -> None:
    reply = check_line(json.dumps(dict(GOOD, a=3.4, v=5.9)), admissible=True)
    assert not isinstance(reply, type(None))
    encoded = json.loads(msgspec.json.encode(reply))
    assert "admissible" in encoded and "projected" in encoded
    projected = encoded["projected"]
    assert projected is not None
    from roverguard.schemas.model import ModelParams, RelativeWaypoint

    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    assert check_go(
        params, 5.9, RelativeWaypoint(x=12.0, y=0.5, vl=2.0, vh=6.0), 0.01, projected
    ).ok
    for lo, hi in encoded["admissible"]:
        assert lo <= hi
    none = json.loads(
        msgspec.json.encode(check_line(json.dumps(dict(GOOD, v=9.0)), admissible=True))
    )
    assert none["admissible"] == [] and none["projected"] is None


def test_random_point_lines_agree_with_the_exact_formula() -> None:
    rng = np.random.default_rng(99)
    lines, expected = [], []
    for _ in range(3000):
        values = {
            "x": float(rng.uniform(-2, 30)),
            "y": float(rng.uniform(-3, 3)),
            "v": float(rng.uniform(0, 10)),
            "k": float(rng.uniform(-0.2, 0.2)),
            "a": float(rng.uniform(-2, 4)),
            "vl": float(rng.uniform(0, 5)),
            "vh": float(rng.uniform(0, 10)),
        }
        line = {
            "kind": "ctrl",
            "params": {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0},
            "v": values["v"],
            "waypoint": {k: values[k] for k in ("x", "y", "vl", "vh")},
            "k": values["k"],
            "a": values["a"],
        }
        lines.append(json.dumps(line).encode())
        row = tuple(
            {**values, "A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0}[n] for n in CTRL_MONITOR.inputs
        )
        expected.append(all(EXACT_CTRL(row)[0]))
    stats = CheckStats()
    replies = [json.loads(r) for r in run_check(lines, admissible=False, stats=stats)]
    assert [r["ok"] for r in replies] == expected
    assert stats.malformed == 0 and 100 < stats.accepted < 2900


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_garbage_is_never_ok(raw: bytes) -> None:
    reply = json.loads(msgspec.json.encode(check_line(raw)))
    try:
        parsed = json.loads(raw)
    except ValueError:
        parsed = None
    if isinstance(parsed, dict) and parsed.get("kind") in ("ctrl", "plant"):
        return  # a check line after all (never seen in practice): other tests judge it
    # Anything else is malformed: never ok, and the reply says why.
    assert reply["ok"] is False
    assert isinstance(reply.get("error"), str) and reply["error"]


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["v", "k", "a", "kind", "params", "waypoint", "t", "zzz"]),
        st.one_of(
            st.none(), st.booleans(), st.floats(allow_nan=False), st.text(max_size=5), st.integers()
        ),
    )
)
def test_mutated_lines_are_never_accepted_when_malformed(changes: dict[str, object]) -> None:
    line = dict(GOOD, **changes)
    reply = json.loads(msgspec.json.encode(check_line(json.dumps(line))))
    types_ok = (
        line.get("kind") in ("ctrl", "plant")
        and all(
            isinstance(line.get(f), (int, float)) and not isinstance(line.get(f), bool)
            for f in ("v", "k", "a")
        )
        and isinstance(line.get("params"), dict)
        and isinstance(line.get("waypoint"), dict)
        and "zzz" not in line
    )
    if not types_ok:
        assert reply["ok"] is False and "error" in reply

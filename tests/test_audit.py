"""roverguard audit: integrity, re-verification, commands, timing, fleets, pictures.

Logs come from the real engine and decision log driven with a fake clock (no sockets),
or are written record by record with the DecisionLogWriter for forged cases.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import tomllib
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.records import Message
from mcaputil import rewrite_mcap
from roverguard.audit.interval import compile_rows
from roverguard.audit.reverify import check_ctrl_rows, relative_bounds
from roverguard.audit.run import audit, audit_command
from roverguard.decisionlog.reading import open_log, verify_chain
from roverguard.decisionlog.writer import DecisionLogWriter
from roverguard.gateway.cli import app
from roverguard.gateway.engine import Clock, Engine
from roverguard.gateway.plan import load_plan, plan_from_bytes
from roverguard.gateway.runtime import DECISION_TOPIC, PLAN_TOPIC, Gateway, register_log_topics
from roverguard.gateway.service import plan_record
from roverguard.monitor.checks import CTRL, check_batch, check_ctrl_box
from roverguard.monitor.frames import relative_waypoint
from roverguard.monitor.model import CTRL_MONITOR, steering_curvature
from roverguard.schemas.audit import AuditReport, audit_json_schema
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.log import record_kind
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams, Verdict
from roverguard.schemas.records import DecisionRecord, PlanRecord, RelativeBox
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "sim" / "worlds" / "rect.toml"
# the same plan as JSON (other bytes, other sha256): what arrives on the plan channel
PLAN_JSON = json.dumps(tomllib.loads(PLAN.read_text())).encode()
PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MS = 1_000_000
# No clock-skew bound and no actuation bound: the state age is the same by the engine
# contract's rule (which adds both) and by the rule before it, so these logs audit clean
# with the engine on either side of that change. Tests of the bounds set them.
CONTRACT_NEUTRAL = {"max_clock_skew_s": 0.0, "actuation_bound_s": 0.0}
WALL0 = 1_800_000_000 * 10**9
MONO0 = 5_000 * MS


class FakeClock:
    def __init__(self) -> None:
        self.ns = 0
        self.wall_skew = 0

    def __call__(self) -> Clock:
        return Clock(MONO0 + self.ns, WALL0 + self.ns + self.wall_skew)


def simulate(
    directory: Path,
    steps: int = 300,
    *,
    silent: tuple[int, int] | None = None,
    key: bytes | None = None,
    vehicle: str = "r1",
    rotate_bytes: int | None = None,
    drop_at: int | None = None,
    swap_at: int | None = None,
    attach_swapped: bool = False,
    swap_content: bool = False,
    setpoint_delay_ms: int = 0,
    state_stamp_lag_ms: int = 0,
    north0: float = 0.0,
    accel: float | None = None,
    config_options: dict[str, object] | None = None,
    metadata_engine: dict[str, object] | None = None,
) -> list[Path]:
    """Drive the real engine along Rect at 50 Hz: state, then a setpoint, every 20 ms.
    ``silent=(a, b)``: no setpoints and no watchdog from step a to b (a T breach).
    The plan is attached and logged on /plan as ``service.build`` does; ``swap_at``: the
    plan channel swaps in Rect as JSON at that step (``attach_swapped``: the log also
    carries that JSON as an attachment)."""
    directory.mkdir(parents=True, exist_ok=True)
    plan = load_plan(PLAN)
    options = {**CONTRACT_NEUTRAL, **(config_options or {})}
    config = EngineConfig(vehicle=vehicle, params=PARAMS, **options)  # type: ignore[arg-type]
    engine = Engine(config, plan)
    attachments = [(PLAN.name, PLAN.read_bytes())]
    if attach_swapped:
        attachments.append(("swapped.json", PLAN_JSON))
    writer = DecisionLogWriter(
        directory,
        stem=vehicle,
        metadata={"config": json.dumps({"engine": metadata_engine or msgspec.to_builtins(config)})},
        attachments=attachments,
        hmac_key=key,
        rotate_bytes=rotate_bytes,
    )
    register_log_topics(writer)
    clock = FakeClock()
    gateway = Gateway(engine, log=writer, clock=clock)
    gateway.log_plan(plan_record(plan, PLAN, PLAN.read_bytes()))
    east, north, psi, v = 30.0, north0, 0.0, 0.0
    k, a = 0.0, 0.0
    dt = 0.02
    for step in range(steps):
        if swap_at is not None and step == swap_at:
            swapped = plan_from_bytes(PLAN_JSON, "json", "zenoh plan")
            record = plan_record(swapped, Path("zenoh:plan"), PLAN_JSON, with_content=swap_content)
            gateway.replace_plan(swapped, record)
            plan = swapped
        if drop_at is not None and step == drop_at:
            with writer._lock:  # what write() does when its queue is full
                seq = writer._next_seq
                writer._next_seq += 1
                writer._drop_locked(seq)
        gateway.on_state(
            StateSample(
                vehicle=vehicle,
                seq=step,
                stamp_ns=clock().wall_ns - state_stamp_lag_ms * MS,
                east=east,
                north=north,
                psi=psi,
                v=v,
            ),
            transport="test",
        )
        quiet = silent is not None and silent[0] <= step < silent[1]
        clock.ns += setpoint_delay_ms * MS  # the setpoint is checked on an older state
        if not quiet:
            wp = plan.waypoint(engine.current_waypoint)
            x, y = relative_waypoint(east, north, psi, wp.east, wp.north)
            target = (wp.vl + wp.vh) / 2
            proposal_a = 1.5 if v < target - 0.5 else (-1.0 if v > target + 0.5 else 0.0)
            if accel is not None:
                proposal_a = accel
            elif step % 37 == 5:
                proposal_a = 9.0  # outside -B <= a <= A: the monitor must reject it
            gateway.on_setpoint(
                Setpoint(
                    vehicle=vehicle,
                    seq=step,
                    stamp_ns=clock().wall_ns,
                    waypoint=engine.current_waypoint,
                    k=steering_curvature(x, y),
                    a=proposal_a,
                ),
                transport="test",
            )
            k, a = engine._in_force.k, engine._in_force.a  # type: ignore[union-attr]
        # the plant: constant k and a for dt (docs/model.md "Plant", closed form, v >= 0)
        s = max(0.0, v * dt + a * dt * dt / 2) if v + a * dt >= 0 else v * v / (2 * -a)
        th = k * s
        if k == 0.0:
            east, north = east + s * math.cos(psi), north + s * math.sin(psi)
        else:
            east += (math.sin(psi + th) - math.sin(psi)) / k
            north += (math.cos(psi) - math.cos(psi + th)) / k
        psi += th
        v = max(0.0, v + a * dt)
        clock.ns += (20 - setpoint_delay_ms) * MS
    gateway.shutdown()
    return writer.paths


def run_audit(paths: list[Path] | Path, **kwargs: object) -> AuditReport:
    return audit([paths] if isinstance(paths, Path) else paths, **kwargs)  # type: ignore[arg-type]


def copy_mcap(src: Path, dst: Path, edit: object = None, attachment: object = None) -> None:
    """Rewrite a log with mcap's Writer; ``edit(seq, data) -> data | None`` per message,
    ``attachment(name, data) -> data`` per attachment."""

    def message(record: Message) -> bytes | None:
        return edit(json.loads(record.data)["seq"], record.data)  # type: ignore[operator,no-any-return]

    rewrite_mcap(
        src,
        dst,
        message=None if edit is None else message,
        attachment=attachment,  # type: ignore[arg-type]
    )


@pytest.fixture(scope="module")
def clean_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    (path,) = simulate(tmp_path_factory.mktemp("clean"))
    return path


# ------------------------------------------------------------------ the fast evaluator


def _random_boxes(
    n: int, seed: int, width: float
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-5.0, 40.0, n)
    kk = rng.uniform(-0.2, 0.2, n)
    y = np.where(
        rng.random(n) < 0.7, kk * x * x / 2 + rng.uniform(-1.2, 1.2, n), rng.uniform(-10, 10, n)
    )
    vl = rng.uniform(0.0, 6.0, n)
    vh = vl + rng.uniform(0.0, 12.0, n)
    v = rng.uniform(0.0, 1.3, n) * vh
    dxy = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, width, n))
    dv = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, width, n))
    lo, hi = relative_bounds(x, y, v, dxy, dv)
    lo.update(k=kk, a=rng.uniform(-2.0, 4.0, n), vl=vl, vh=vh)
    return lo, hi


def test_modelplex_monitor_agrees_with_the_engines_on_points() -> None:
    """Two independent sources of the controller monitor, clause by clause: the audit's
    (KeYmaera X's ModelPlex output, its own parser and evaluators) and the engine's
    (model.py's transcription of docs/model.md), on random points and on points exactly on
    Go.range, Go.brake, Ann's curvature bound and the limits."""
    rng = np.random.default_rng(3)
    n = 20_000
    cols = {
        "x": rng.uniform(-5.0, 40.0, n),
        "y": rng.uniform(-10.0, 10.0, n),
        "v": rng.uniform(0.0, 20.0, n),
        "k": rng.uniform(-0.5, 0.5, n),
        "a": rng.uniform(-2.0, 4.0, n),
        "vl": rng.uniform(0.0, 8.0, n),
        "vh": rng.uniform(0.0, 20.0, n),
    }
    on_annulus = rng.random(n) < 0.5
    cols["y"] = np.where(
        on_annulus, cols["k"] * cols["x"] ** 2 / 2 + rng.uniform(-1, 1, n), cols["y"]
    )
    cols["a"][:500] = -1.5
    cols["a"][500:1000] = -cols["v"][500:1000] / 0.1
    cols["k"][1000:1500] = 1.0
    cols["vh"][1500:2000] = cols["vl"][1500:2000] + 0.35
    cols["v"][2000:2500] = cols["vh"][2000:2500]
    cols["vl"][2500:3000] = 0.0
    params = {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0}
    reference = check_batch(
        CTRL, {**cols, **{name: np.full(n, value) for name, value in params.items()}}
    )
    got = check_ctrl_rows(params, cols, cols)
    names = [clause.name for clause in CTRL_MONITOR.clauses]
    assert np.array_equal(got.ok, np.all(reference.clause_ok, axis=0))
    # ModelPlex writes d = |(x, y)|inf as "|y| or x" (docs/model.md): with x <= 0 (which
    # x>0 rejects anyway) its Go.upper and Go.lower may differ from max(|x|, |y|)'s.
    ahead = cols["x"] > 0
    for name in got.clause_names:
        mine = got.holds[got.clause_names.index(name)][ahead]
        theirs = reference.clause_ok[names.index(name)][ahead]
        assert np.array_equal(mine, theirs), (name, np.flatnonzero(mine != theirs)[:5])
    assert not got.undecided.any()  # points always decide (exactly, where needed)
    assert got.ok.sum() > 500 and (~got.ok).sum() > 1000


@pytest.mark.parametrize(
    "params", [(3.5, 1.5, 0.1, 1.0), (1.0, 3.0, 0.05, 0.3), (0.1, 0.1, 1 / 3, 2.5)]
)
def test_audit_box_verdicts_never_contradict_the_engines(params: tuple[float, ...]) -> None:
    """On boxes both evaluators are sound, so they never contradict each other: a box
    the engine certifies is never one the audit shows to fail somewhere, and a box the
    audit certifies has no point the engine's exact evaluator rejects."""
    A, B, T, eps = params
    lo, hi = _random_boxes(3000, seed=int(A * 10), width=0.5)
    got = check_ctrl_rows({"A": A, "B": B, "T": T, "eps": eps}, lo, hi)
    model = ModelParams(A=A, B=B, T=T, eps=eps)
    fails = np.any(got.fails, axis=0)
    certified = 0
    for row in range(3000):
        boxes = {
            name: (float(lo[name][row]), float(hi.get(name, lo[name])[row]))
            for name in ("x", "y", "v")
        }
        boxes.update({name: (float(lo[name][row]),) * 2 for name in ("k", "a", "vl", "vh")})
        engine_ok = check_ctrl_box(model, boxes).ok
        assert not (engine_ok and fails[row]), row
        certified += engine_ok
        if got.ok[row]:
            corner = {name: boxes[name][row % 2] for name in boxes}
            assert check_ctrl_box(model, {n: (c, c) for n, c in corner.items()}).ok, row
    assert certified > 10 and got.ok.sum() >= certified * 0.95


def test_fast_filter_is_sound_against_an_independent_exact_reading() -> None:
    """Certainly-true rows hold, certainly-false rows fail, at the box corners, by the
    ModelPlex formula evaluated exactly by the test suite's own parser (tests/kyx.py)."""
    from fractions import Fraction

    from kyx import compile_formula, parse
    from roverguard.audit.kyx import KYX_FILE, ctrl_monitor

    formula, order = compile_formula(parse(KYX_FILE.read_text()))
    params = {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0}
    lo, hi = _random_boxes(2000, seed=9, width=1e-9)
    monitor = ctrl_monitor()
    program = compile_rows(monitor.clauses, params)
    certain_t, certain_f = program.function(lo, hi)
    assert not (certain_t & certain_f).any()
    ten, hundred = Fraction(10), Fraction(100)

    def exact(x: float, y: float, v: float, row: int) -> bool:
        env = {
            "xgpost": ten * Fraction(y),
            "ygpost": ten * Fraction(x),
            "kpost": hundred * Fraction(float(lo["k"][row])),
            "apost": ten * Fraction(float(lo["a"][row])),
            "vlpost": ten * Fraction(float(lo["vl"][row])),
            "vhpost": ten * Fraction(float(lo["vh"][row])),
            "v": ten * Fraction(v),
            "vpost": ten * Fraction(v),
            "tpost": Fraction(0),
            "A": ten * Fraction(params["A"]),
            "B": ten * Fraction(params["B"]),
            "T": ten * Fraction(params["T"]),
            "eps": Fraction(params["eps"]),
        }
        return bool(formula(*(env[name] for name in order)))

    decided_true = decided_false = 0
    for row in range(0, 2000, 3):
        for pick in (lo, hi):
            truth = exact(float(pick["x"][row]), float(pick["y"][row]), float(pick["v"][row]), row)
            if certain_t[:, row].all():
                assert truth, row
                decided_true += 1
            if certain_f[:, row].any():
                assert not truth, row
                decided_false += 1
    assert decided_true > 50 and decided_false > 50
    # the annulus clause compiles alone (the fallback's steering check)
    ann = compile_rows([("Ann", monitor.clause("Ann"))], {"eps": 1.0})
    t, f = ann.function(
        {"x": np.array([10.0]), "y": np.array([0.0]), "k": np.array([0.0])},
        {"x": np.array([10.0]), "y": np.array([0.0])},
    )
    assert t.all() and not f.any()


# ------------------------------------------------------------------ whole logs


def test_clean_log_passes(clean_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = run_audit(clean_log)
    (run,) = report.runs
    assert report.exit_code == 0 and run.ok, run.findings
    assert run.chain.status == "intact" and run.chain.closed is True
    assert run.reverify.checked > 200 and run.reverify.unsound_accepts == 0
    assert run.reverify.boxes == run.reverify.checked  # the engine always checks boxes
    assert run.commands.mismatches == 0 and run.commands.unchecked == 0
    assert run.commands.fallback_checked > 0  # a = 9 proposals were replaced
    assert run.stats.ctrl_failures > 0 and run.stats.clause_failures.get("Go.range", 0) > 0
    assert run.timing.T_breaches == 0
    assert run.stats.decisions == run.commands.accepted_checked + run.commands.fallback_checked
    assert run.stats.average_speed > 0
    assert audit_command([clean_log], False, False, None, None) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "Table II" in out


def test_json_report_validates_against_its_schema(
    clean_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert audit_command([clean_log], True, True, None, None) == 0
    text = capsys.readouterr().out
    report = msgspec.json.decode(text, type=AuditReport)
    assert report.total.stats.decisions == report.runs[0].stats.decisions
    schema = audit_json_schema()
    assert schema["$ref"].endswith("/AuditReport")
    assert "Finding" in schema["$defs"]


def test_altered_record_is_found_at_its_link(clean_log: Path, tmp_path: Path) -> None:
    target = 59  # seq 0 is the run's start record, seq 1 the /plan record

    def edit(seq: int, data: bytes) -> bytes:
        if seq == target:
            assert b'"v":' in data
            return data.replace(b'"v":', b'"v":1', 1)
        return data

    tampered = tmp_path / "tampered.mcap"
    copy_mcap(clean_log, tampered, edit)
    report = run_audit(tampered)
    run = report.runs[0]
    assert report.exit_code == 1
    assert run.chain.status == "broken" and run.chain.break_seq == target
    assert run.chain.break_position == target  # messages are in seq order in the file
    assert run.chain.following_records > 0
    # only one record was altered: every later record still chains onto its stored
    # predecessor, so the alteration is isolated to that one link
    assert run.chain.following_consistent == run.chain.following_records
    assert run.chain.following_breaks == []
    assert any(f.kind == "chain" and f.seq == target for f in run.findings)


def test_keyed_chain(tmp_path: Path) -> None:
    key = b"s" * 32
    paths = simulate(tmp_path / "k", steps=40, key=key)
    assert run_audit(paths, key=key).exit_code == 0
    no_key = run_audit(paths)
    assert no_key.exit_code == 1 and no_key.runs[0].chain.status == "unverified"
    wrong = run_audit(paths, key=b"w" * 32).runs[0].chain
    assert wrong.status == "broken" and wrong.break_seq == 0


def _record(
    seq: int, *, a: float, outcome: str, command_a: float | None = None, k: float = 0.0
) -> DecisionRecord:
    state = StateSample(
        vehicle="r1", seq=seq, stamp_ns=WALL0 + seq * 20 * MS, east=30.0, north=0.0, psi=0.0, v=5.0
    )
    setpoint = Setpoint(
        vehicle="r1", seq=seq, stamp_ns=WALL0 + seq * 20 * MS, waypoint="s_mid", k=k, a=a
    )
    relative = RelativeBox(x=90.0, y=0.0, vl=8.0, vh=18.0, v=5.0, dxy=1e-12)
    mono = MONO0 + seq * 20 * MS
    source = "accepted" if outcome == "accepted" else "fallback"
    sent_a = a if command_a is None else command_a
    command = Command(
        vehicle="r1",
        seq=seq + 1,
        decision_seq=seq + 1,
        source=source,
        reason=source if outcome == "accepted" else "brake-steer",
        waypoint="s_mid",
        k=k,
        a=sent_a,
        v_target=max(0.0, 5.0 + sent_a * 0.1),
        decided_ns=mono,
        valid_until_ns=mono + 100 * MS,
        valid_until_wall_ns=WALL0 + seq * 20 * MS + 100 * MS,
    )
    return DecisionRecord(
        seq=seq + 1,
        vehicle="r1",
        kind="setpoint",
        decided_mono_ns=mono,
        decided_wall_ns=WALL0 + seq * 20 * MS,
        setpoint=setpoint,
        state=state,
        state_received_mono_ns=mono,
        current_waypoint="s_mid",
        waypoint="s_mid",
        params=PARAMS,
        relative=relative,
        verdict=Verdict(ok=outcome == "accepted"),
        outcome=outcome,
        reasons=() if outcome == "accepted" else ("monitor", "brake-steer"),  # type: ignore[arg-type]
        command=command,
    )


def _write(
    directory: Path,
    records: list[DecisionRecord],
    *,
    plan: tuple[str, bytes] = (PLAN.name, PLAN.read_bytes()),
) -> Path:
    """A log of these decision records, with ``plan`` attached and its /plan record."""
    directory.mkdir()
    writer = DecisionLogWriter(directory, stem="forged", attachments=[plan])
    register_log_topics(writer)
    writer.write(
        PLAN_TOPIC,
        PlanRecord(
            name="Rect",
            source=f"/plans/{plan[0]}",
            sha256=hashlib.sha256(plan[1]).hexdigest(),
            start="sw_out",
            waypoints=12,
            segments=12,
        ),
        WALL0 - MS,
    )
    for record in records:
        writer.write(DECISION_TOPIC, record, record.decided_wall_ns)
    writer.close()
    return writer.paths[0]


def test_forged_accept_is_an_unsound_accept(tmp_path: Path) -> None:
    good = [_record(i, a=0.5, outcome="accepted") for i in range(5)]
    forged = _record(5, a=9.0, outcome="accepted")  # a > A: the model rejects it
    path = _write(tmp_path / "f", [*good, forged])
    run = run_audit(path).runs[0]
    assert run.chain.status == "intact"  # written by the real writer: only the audit sees it
    assert run.reverify.unsound_accepts == 1
    (finding,) = [f for f in run.findings if f.kind == "unsound-accept"]
    assert finding.seq == forged.seq and "Go.range" in finding.message
    assert audit_command([path], True, False, None, None) == 1


def test_command_neither_setpoint_nor_fallback_is_flagged(tmp_path: Path) -> None:
    records = [
        _record(0, a=0.5, outcome="accepted"),
        _record(1, a=0.5, outcome="accepted", command_a=0.6),  # sent other than accepted
        _record(2, a=9.0, outcome="rejected", command_a=1.0),  # "fallback" that accelerates
        _record(3, a=9.0, outcome="rejected", command_a=-1.5),  # the defined fallback
    ]
    path = _write(tmp_path / "c", records)
    run = run_audit(path).runs[0]
    bad = sorted(f.seq for f in run.findings if f.kind == "command-mismatch")
    assert bad == [2, 3]
    assert run.commands.fallback_checked == 2 and run.reverify.unsound_accepts == 0
    assert run_audit(path).exit_code == 1


def test_torn_log_is_named_with_the_recover_command(clean_log: Path, tmp_path: Path) -> None:
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(clean_log.read_bytes()[: clean_log.stat().st_size // 2])
    report = run_audit(torn)
    run = report.runs[0]
    assert report.exit_code == 1 and run.files[0].torn
    assert run.files[0].recover_command == f"roverguard recover {torn}"
    assert any(f.kind == "torn" and f"roverguard recover {torn}" in f.message for f in run.findings)


def test_gap_is_reported(tmp_path: Path) -> None:
    paths = simulate(tmp_path / "g", steps=30, drop_at=10)
    run = run_audit(paths).runs[0]
    assert run.chain.status == "intact"  # the hole is declared by a gap record
    assert run.gaps.gap_records == 1 and run.gaps.missing == 1 and not run.gaps.undeclared
    assert any(f.kind == "gap" for f in run.findings)
    assert run_audit(paths).exit_code == 1
    # a record removed after the fact: an undeclared hole and a broken chain
    cut = tmp_path / "cut.mcap"
    copy_mcap(paths[0], cut, lambda seq, data: None if seq == 20 else data)
    cut_run = run_audit(cut).runs[0]
    assert cut_run.gaps.undeclared == [(20, 20)] and cut_run.chain.status == "broken"


def test_a_log_cut_at_its_end_is_reported_not_closed(clean_log: Path, tmp_path: Path) -> None:
    """Without its end record a run's chain still verifies (a truncation leaves no hole):
    the audit says the run was not closed, which a crash or kill -9 also leaves."""
    from roverguard.decisionlog.reading import open_log
    from roverguard.schemas.log import END_TOPIC

    entries = list(open_log(clean_log))
    assert entries[-1].topic == END_TOPIC
    cut = tmp_path / "cut.mcap"
    copy_mcap(clean_log, cut, lambda seq, data: None if seq == entries[-1].seq else data)
    run = run_audit(cut).runs[0]
    assert run.chain.status == "intact" and run.chain.closed is False


def test_T_breach_fails_only_with_strict(tmp_path: Path) -> None:
    # An engine that only counts plant-monitor failures: with the default reaction, the
    # first state after T without a decision (PM.time fails) would issue the fallback.
    paths = simulate(
        tmp_path / "t", steps=60, silent=(20, 30), config_options={"on_plant_failure": "count"}
    )
    plain, strict = run_audit(paths), run_audit(paths, strict=True)
    assert plain.runs[0].timing.T_breaches == 1
    assert plain.runs[0].timing.max_interval_s == pytest.approx(0.22)
    assert plain.exit_code == 0 and strict.exit_code == 1
    assert any(f.kind == "T-breach" for f in strict.runs[0].findings)


def test_fleet_groups_rotated_files_and_sums_per_vehicle(tmp_path: Path) -> None:
    rotated = simulate(tmp_path / "fleet" / "a", steps=200, rotate_bytes=8192, vehicle="r1")
    assert len(rotated) > 1
    simulate(tmp_path / "fleet" / "b", steps=50, vehicle="r2")
    for path in (tmp_path / "fleet").glob("*/*.mcap"):
        shutil.move(path, tmp_path / "fleet" / path.name)
    report = audit([tmp_path / "fleet"])
    assert report.exit_code == 0, [r.findings for r in report.runs]
    assert sorted(len(r.files) for r in report.runs) == [1, len(rotated)]
    assert [v.vehicle for v in report.vehicles] == ["r1", "r2"]
    assert report.total.stats.decisions == sum(r.stats.decisions for r in report.runs)
    # one rotated file missing: reported, and the run fails
    missing = sorted((tmp_path / "fleet").glob("r1-*.mcap"))[1]
    missing.unlink()
    broken = audit([str(tmp_path / "fleet" / "r1-*.mcap")])
    assert broken.exit_code == 1
    assert "missing-file" in broken.runs[0].findings_total


def test_plot_is_written(clean_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "audit.png"
    assert audit_command([clean_log], False, False, out, None) == 0
    assert out.stat().st_size > 10_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_such_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert audit_command([tmp_path / "nope.mcap"], False, False, None, None) == 2
    assert "nope.mcap: no such file" in capsys.readouterr().err


# ------------------------------------------------------------------ the plan attachment


def _findings(run: object, kind: str) -> list[str]:
    return [f.message for f in run.findings if f.kind == kind]  # type: ignore[attr-defined]


def test_altered_plan_attachment_fails(clean_log: Path, tmp_path: Path) -> None:
    """The attachment is outside the hash chain: verify still says intact, the audit
    compares its sha256 with the /plan record (inside the chain) and fails."""
    recorded = hashlib.sha256(PLAN.read_bytes()).hexdigest()

    def flip(name: str, data: bytes) -> bytes:
        return data[:50] + bytes(b ^ 1 for b in data[50:150]) + data[150:]

    flipped = tmp_path / "flipped.mcap"
    copy_mcap(clean_log, flipped, attachment=flip)
    # the start record chains the attachment's sha256: verification fails too
    broken = verify_chain([flipped])
    assert broken is not None and "attachments" in broken.reason
    report = run_audit(flipped)
    run = report.runs[0]
    assert report.exit_code == 1 and not run.ok
    (message,) = _findings(run, "plan")
    assert "'rect.toml'" in message and recorded in message
    assert hashlib.sha256(flip("", PLAN.read_bytes())).hexdigest() in message
    # the altered plan is not used: the fallbacks that need it are unchecked
    assert run.commands.unchecked == 1  # the shutdown fallback
    assert run.commands.unchecked_by_cause == {"plan-altered": 1}
    assert audit_command([flipped], False, False, None, None) == 1

    # an alteration that still parses (a waypoint moved by 1 m) is found the same way
    def move(name: str, data: bytes) -> bytes:
        assert b"east =   120.0" in data
        return data.replace(b"east =   120.0", b"east =   121.0", 1)

    moved = tmp_path / "moved.mcap"
    copy_mcap(clean_log, moved, attachment=move)
    moved_run = run_audit(moved).runs[0]
    assert not moved_run.ok and len(_findings(moved_run, "plan")) == 1


def test_unparsable_plan_attachment_fails(tmp_path: Path) -> None:
    junk = b"name = 'Rect'\nwaypoints = [ { id = 1 } ]\n"
    path = _write(tmp_path / "u", [_record(0, a=0.5, outcome="accepted")], plan=("p.toml", junk))
    run = run_audit(path).runs[0]
    assert not run.ok
    (message,) = _findings(run, "plan")
    assert "'p.toml'" in message and "does not parse" in message


def test_attachment_without_plan_record_is_not_trusted(clean_log: Path, tmp_path: Path) -> None:
    stripped = tmp_path / "no-plan-record.mcap"
    copy_mcap(clean_log, stripped, lambda seq, data: None if b'"sha256"' in data else data)
    run = run_audit(stripped).runs[0]
    assert not run.ok
    assert any("no /plan record" in m for m in _findings(run, "plan"))
    assert run.commands.unchecked_by_cause == {"no-plan-record": 1}


def test_unchecked_command_fails_the_audit(tmp_path: Path) -> None:
    """A plan swapped in at run time is in the log only as its hash: the fallbacks that
    need it went out unchecked, and that fails the audit, with or without --strict."""
    paths = simulate(tmp_path / "s", steps=60, swap_at=30)
    plain, strict = run_audit(paths), run_audit(paths, strict=True)
    run = plain.runs[0]
    assert run.chain.status == "intact" and not _findings(run, "plan")
    (note,) = _findings(run, "plan-unavailable")
    assert "zenoh:plan" in note and "swapped in at run time" in note
    assert run.commands.unchecked == 1 and run.commands.unchecked_by_cause == {"plan-swapped": 1}
    (unchecked,) = _findings(run, "unchecked-command")
    assert "went out" in unchecked and "zenoh:plan" in unchecked
    assert plain.exit_code == 1 and strict.exit_code == 1
    # the decisions before the swap were checked against the attached plan
    assert run.commands.fallback_checked > 0


def test_swapped_plan_is_used_when_the_log_carries_it(tmp_path: Path) -> None:
    paths = simulate(tmp_path / "s", steps=60, swap_at=30, attach_swapped=True)
    report = run_audit(paths)
    run = report.runs[0]
    assert report.exit_code == 0, run.findings
    assert run.commands.unchecked == 0 and not _findings(run, "plan-unavailable")


def test_swapped_plan_is_used_when_its_record_carries_it(tmp_path: Path) -> None:
    """As the gateway logs a plan swapped in over Zenoh: its /plan record carries the
    plan's JSON (inside the hash chain), and the fallbacks under it are recomputed."""
    paths = simulate(tmp_path / "s", steps=60, swap_at=30, swap_content=True)
    report = run_audit(paths)
    run = report.runs[0]
    assert report.exit_code == 0, run.findings
    assert run.commands.unchecked == 0 and not _findings(run, "plan-unavailable")
    assert not _findings(run, "plan")


def test_an_accept_on_a_box_that_is_not_the_states_fails(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A gateway whose frame transform is off by 0.4 m still logs consistent records
    (chain intact, every verdict true on the box it used): the audit recomputes the box
    from the recorded state and the plan, and fails the run."""
    from roverguard.gateway import engine as engine_module

    def shifted(self: Engine, sample: StateSample, waypoint_id: str) -> RelativeBox:
        box = engine_module.relative_box(self.plan, sample, waypoint_id)
        return msgspec.structs.replace(box, x=box.x + 0.4)

    monkeypatch.setattr(Engine, "_relative", shifted)
    paths = simulate(tmp_path / "s", steps=40)
    report = run_audit(paths)
    run = report.runs[0]
    assert run.chain.status == "intact" and not _findings(run, "unsound-accept")
    mismatches = _findings(run, "input-mismatch")
    assert mismatches and "narrower (x)" in mismatches[0] and "under-widened" in mismatches[0]
    assert report.exit_code == 1


def test_the_audit_recomputes_the_state_age_widening(tmp_path: Path) -> None:
    """Setpoints checked 7 ms after their state: the engine widens each box for the
    motion since (aged_box); the audit recomputes that from the recorded stamps and the
    decisions' curvatures, bit for bit, for accepts and fallbacks alike."""
    paths = simulate(tmp_path / "s", steps=120, setpoint_delay_ms=7)
    report = run_audit(paths)
    run = report.runs[0]
    assert report.exit_code == 0, run.findings
    decisions = [
        e.envelope.record
        for e in open_log(paths[0], {"/decision": DecisionRecord})
        if record_kind(e.topic) == "/decision"
    ]
    aged = [
        d.relative
        for d in decisions
        if d.kind == "setpoint" and d.relative is not None and d.relative.age_s > 0
    ]
    assert aged and all(r.age_s == 0.007 for r in aged)


def test_an_accept_on_a_box_not_widened_for_the_state_age_fails(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def unaged(self: Engine, sensed: object, waypoint_id: str, now: Clock) -> RelativeBox:
        return self._relative(sensed.sample, waypoint_id)  # type: ignore[attr-defined]

    monkeypatch.setattr(Engine, "_decision_relative", unaged)
    monkeypatch.setattr(Engine, "_aged_relative", unaged)
    paths = simulate(tmp_path / "s", steps=60, setpoint_delay_ms=7)
    run = run_audit(paths).runs[0]
    mismatches = _findings(run, "input-mismatch")
    assert mismatches and all("age 7000000 ns" in m for m in mismatches)
    assert run.reverify.narrow_boxes > 50


def test_states_measured_too_long_ago_brake_stale_and_the_audit_agrees(tmp_path: Path) -> None:
    """Each state arrives at once but was measured 75 ms before (its own stamp), beyond
    max_state_age + the skew bound (70 ms): the engine brakes at B ("brake-stale"), and
    the audit must judge staleness by the same rule, not by the receipt time alone."""
    # 0.4 m off the path: steering toward the waypoint (brake-steer) would differ from
    # brake-stale's held k = 0, so a wrong staleness rule shows as a mismatch.
    paths = simulate(tmp_path / "s", steps=40, state_stamp_lag_ms=75, north0=0.4)
    report = run_audit(paths)
    run = report.runs[0]
    assert report.exit_code == 0, run.findings
    assert run.commands.by_reason.get("brake-stale", 0) >= 30
    assert run.commands.mismatches == 0


# ------------------------------------------------------------------ --plot errors


@pytest.mark.parametrize("where", ["missing-dir", "directory"])
def test_unwritable_plot_path_exits_2_before_the_audit(
    where: str, clean_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "nope" / "x.png" if where == "missing-dir" else tmp_path
    assert audit_command([clean_log], False, False, out, None) == 2
    captured = capsys.readouterr()
    assert str(out) in captured.err and "--plot" in captured.err
    assert captured.out == ""  # refused before the audit ran
    result = CliRunner().invoke(app, ["audit", str(clean_log), "--plot", str(out)])
    assert result.exit_code == 2
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output


def test_plot_check_leaves_no_file(clean_log: Path, tmp_path: Path) -> None:
    from roverguard.audit.run import check_plot_target

    target = tmp_path / "p.png"
    check_plot_target(target)
    assert not target.exists()

"""``roverguard audit``: re-verify a decision log after the fact, independently of the
code that wrote it (docs/model.md throughout).

The audit imports nothing from the engine, the runtime or the model's transcription
(``engine``, ``runtime``, ``model``, ``monitor``, ``evaluate``, ``admissible``): an auditor
must not share the audited code's mistakes. What it uses is its own: the controller
monitor KeYmaera X derived (ModelPlex, ``audit_kyx``), its own sound evaluators
(``audit_interval``), its own box reconstruction (``audit_box``), plan-progress replay
(``audit_progress``) and fallback derivation (``audit_commands``); from the rest of the
package only the schemas, the plan parser and the log reader.

For every log (or every run of a fleet, rotated files grouped by run id):

* Integrity: every file a whole MCAP file (a torn one is named with the
  ``roverguard recover FILE`` command); holes in the sequence numbers and the gap
  records declaring them; the hash chain (``verify_runs``, keyed when a key is given),
  with the first broken link and what follows it; whether the run's metadata (its
  config) and attachments (its plan) are chained by its start record ("metadata not
  chained" for logs from before start records).
* Config: the engine's rules the audit applies (ages, skew bound, actuation bound,
  policy, speed cap) are the run's config; every decision's params must be its params.
* Plan progress (docs/model.md "Plans"): replayed from the logged states; every state where
  the engine's recorded progress departs from the replay is a "progress" finding, and
  each decision is judged against the replayed current waypoint.
* Re-verification (docs/model.md "Controller monitor", "Arithmetic"): every accepted command
  (as sent, after any speed cap) and every projected fallback must pass ModelPlex's
  controller monitor on the box the logged inputs imply toward the replayed current
  waypoint (``audit_box.implied_box``: frame transform and sensing error, aged for the
  clock-skew bound, stamp error and actuation bound, widened for the motion the plant
  allows); failing is an *unsound accept*, undecided is "undecided", not a pass. A
  logged box narrower than the implied one is an "input-mismatch" (the engine
  under-widened). Decisions the monitor rejected are recomputed on their logged box.
* Commands (docs/model.md "Fallback", the execution contract): every field an actuator
  reads (k, a, v_basis, v_target, decided_ns, valid_until_ns, valid_until_wall_ns,
  waypoint) is the accepted setpoint's (or its capped form) or the fallback the model
  prescribes at that time, recomputed (``audit_commands``). A fallback that cannot be
  recomputed (no usable plan) was still sent: "unchecked-command", which fails too.
* Timing (docs/model.md "Plant", t <= T): decision intervals longer than T, setpoint and
  state ages, watchdog fallbacks, clocks going backwards or disagreeing.
* Statistics in the shape of the paper's Table II.
"""

from __future__ import annotations

import glob as _glob
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Generic, TypeVar

import msgspec
import numpy as np
import numpy.typing as npt
from roverguard.gateway.audit_box import Command as PlantCommand
from roverguard.gateway.audit_box import (
    ImpliedBox,
    contains,
    curvature_in_force,
    implied_box,
    measurement_ns,
    predicted_part,
    seconds_to_ns,
)
from roverguard.gateway.audit_commands import (
    capped,
    close,
    fallback_acceleration,
    profile_end,
    steering_curvature,
)
from roverguard.gateway.audit_interval import RowVerdicts, check_rows, compile_rows
from roverguard.gateway.audit_kyx import ctrl_monitor
from roverguard.gateway.audit_progress import EventKind, replay
from roverguard.schemas.audit import (
    FAILING_KINDS,
    STRICT_KINDS,
    AuditReport,
    ChainReport,
    CommandReport,
    FileReport,
    Finding,
    FindingKind,
    GapReport,
    ReverifyReport,
    RunReport,
    Stats,
    Summary,
    TimingReport,
)
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.log import (
    CHAIN_KEYED,
    GAP_TOPIC,
    META_CHAIN,
    META_FILE_INDEX,
    META_LOG,
    META_RUN,
    META_RUN_ID,
    GapRecord,
)
from roverguard.schemas.records import PlanRecord, RelativeBox

__all__ = [
    "AuditError",
    "PlotData",
    "RowVerdicts",
    "audit",
    "audit_command",
    "audit_run",
    "check_ctrl_rows",
    "check_plot_target",
    "compile_rows",
    "expand_paths",
    "group_runs",
    "print_report",
    "relative_bounds",
    "summary_lines",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


# =========================================================================== sound verdicts


def check_ctrl_rows(
    params: Mapping[str, float],
    lo: Mapping[str, FloatArray],
    hi: Mapping[str, FloatArray],
) -> RowVerdicts:
    """The controller monitor KeYmaera X derived (ModelPlex, audit_kyx) on many rows of
    one parameter set: x, y, v boxes from ``lo``/``hi``, k, a, vl, vh points (``lo``).
    A row passes only if the formula holds on its whole box: the vectorised interval
    filter first, exact rational interval arithmetic with bisection for what it leaves
    undecided (audit_interval); what neither decides is ``undecided``, not a pass."""
    return check_rows(ctrl_monitor(), params, lo, hi)


def relative_bounds(
    x: FloatArray, y: FloatArray, v: FloatArray, dxy: FloatArray, dv: FloatArray
) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    """The boxes of relative waypoints given as centre and half-widths: x, y widened by
    dxy and v by dv, each bound one ulp outward; v's lower bound at least 0; rows with
    dxy == 0 (dv == 0) keep x, y (v) as points."""
    with np.errstate(all="ignore"):
        x_lo = np.where(dxy == 0.0, x, np.nextafter(x - dxy, -np.inf))
        x_hi = np.where(dxy == 0.0, x, np.nextafter(x + dxy, np.inf))
        y_lo = np.where(dxy == 0.0, y, np.nextafter(y - dxy, -np.inf))
        y_hi = np.where(dxy == 0.0, y, np.nextafter(y + dxy, np.inf))
        v_lo = np.where(dv == 0.0, v, np.maximum(0.0, np.nextafter(v - dv, -np.inf)))
        v_hi = np.where(dv == 0.0, v, np.nextafter(v + dv, np.inf))
    return {"x": x_lo, "y": y_lo, "v": v_lo}, {"x": x_hi, "y": y_hi, "v": v_hi}


# =========================================================================== reading logs

R = TypeVar("R")

DECISION_TOPIC = "/decision"  # roverguard.gateway.runtime.DECISION_TOPIC
STATE_TOPIC = "/state"  # roverguard.gateway.runtime.STATE_TOPIC
PLAN_TOPIC = "/plan"
CLOCK_DISAGREEMENT_S = 0.05
"""Wall and monotonic time between two decisions may differ by this much (NTP slews
stay far below it; a step of the wall clock does not) before it is reported."""
MAX_FINDINGS_PER_KIND = 20
"""Findings listed per kind and run; ``findings_total`` counts all of them."""


class AuditError(Exception):
    """An audit that cannot start (no such file, bad key file): names the file and what."""


# Light views of the records: only the fields the audit reads. msgspec skips the others
# while decoding, which is what makes the decode fast; unknown fields are allowed so
# these views keep reading logs written by newer versions (schemas/records.py rules).
class _Env(msgspec.Struct, Generic[R], frozen=True):
    seq: int
    record: R


class _SeqOnly(msgspec.Struct, frozen=True):
    seq: int


class _Params(msgspec.Struct, frozen=True):
    A: float
    B: float
    T: float
    eps: float


class _Setpoint(msgspec.Struct, frozen=True):
    stamp_ns: int
    waypoint: str
    k: float
    a: float


class _Sample(msgspec.Struct, frozen=True):
    stamp_ns: int
    east: float
    north: float
    psi: float
    v: float
    pos_err: float = 0.0
    v_err: float = 0.0
    stamp_err_ns: int = 0


class _Command(msgspec.Struct, frozen=True):
    source: str
    reason: str
    waypoint: str
    k: float
    a: float
    v_target: float = 0.0
    decided_ns: int | None = None
    valid_until_ns: int | None = None
    valid_until_wall_ns: int | None = None
    v_basis: float | None = None  # None: a log from before the execution contract


class _Verdict(msgspec.Struct, frozen=True):
    ok: bool
    failed: tuple[str, ...] = ()


class _Decision(msgspec.Struct, frozen=True):
    seq: int
    vehicle: str
    kind: str
    decided_mono_ns: int
    decided_wall_ns: int
    current_waypoint: str
    params: _Params
    outcome: str
    setpoint: _Setpoint | None = None
    state: _Sample | None = None
    state_received_mono_ns: int | None = None
    relative: RelativeBox | None = None
    relative_parts: tuple[RelativeBox, ...] = ()
    verdict: _Verdict | None = None
    reasons: tuple[str, ...] = ()
    command: _Command | None = None


class _State(msgspec.Struct, frozen=True):
    seq: int
    received_mono_ns: int
    sample: _Sample
    received_wall_ns: int = 0
    relative: RelativeBox | None = None
    plant: _Verdict | None = None
    rejected: str | None = None
    advanced_to: str | None = None


_DECODE_DECISION = msgspec.json.Decoder(_Env[_Decision])
_DECODE_STATE = msgspec.json.Decoder(_Env[_State])
_DECODE_GAP = msgspec.json.Decoder(_Env[GapRecord])
_DECODE_PLAN = msgspec.json.Decoder(_Env[PlanRecord])
_DECODE_SEQ = msgspec.json.Decoder(_SeqOnly)


@dataclass
class _FileMeta:
    path: Path
    run_id: str
    file_index: int
    chain: str
    torn: bool
    run_meta: dict[str, str]
    error: str = ""


def _read_meta(path: Path) -> _FileMeta:
    """The file's log metadata, read from the front of the file (works on torn files)."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader
    from roverguard.gateway.decision_log import DecisionLogError, is_torn

    try:
        torn = is_torn(path)
    except DecisionLogError as exc:
        return _FileMeta(path, f"?{path}", 0, "", False, {}, str(exc))
    log_meta: dict[str, str] | None = None
    run_meta: dict[str, str] = {}
    error = ""
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, validate_crcs=False).records:
                if isinstance(record, Metadata):
                    if record.name == META_LOG:
                        log_meta = dict(record.metadata)
                    elif record.name == META_RUN:
                        run_meta = dict(record.metadata)
                    if log_meta is not None and (run_meta or record.name == META_RUN):
                        break
    except Exception as exc:  # a torn or foreign file: report what we have
        error = f"{type(exc).__name__}: {exc}"
    if log_meta is None:
        return _FileMeta(
            path,
            f"?{path}",
            0,
            "",
            torn,
            {},
            error or f"no {META_LOG!r} metadata: not a roverguard log",
        )
    try:
        index = int(log_meta.get(META_FILE_INDEX, "0"))
    except ValueError:
        index = 0
    return _FileMeta(
        path,
        log_meta.get(META_RUN_ID, f"?{path}"),
        index,
        log_meta.get(META_CHAIN, ""),
        torn,
        run_meta,
    )


def expand_paths(paths: Sequence[Path | str]) -> list[Path]:
    """Files, directories (their ``*.mcap``) and globs, in order, without duplicates."""
    from roverguard.gateway.decision_log import log_files

    found: list[Path] = []
    for item in paths:
        path = Path(item)
        if path.is_dir():
            found.extend(log_files(path))
        elif path.exists():
            found.append(path)
        elif any(ch in str(item) for ch in "*?["):
            found.extend(Path(p) for p in sorted(_glob.glob(str(item))))
        else:
            raise AuditError(f"{item}: no such file or directory")
    unique: list[Path] = []
    seen: set[Path] = set()
    for path in found:
        resolved = path.resolve()
        if resolved not in seen:
            seen.add(resolved)
            unique.append(path)
    if not unique:
        raise AuditError(f"{', '.join(str(p) for p in paths)}: no .mcap files found")
    return unique


def group_runs(paths: Sequence[Path]) -> list[list[_FileMeta]]:
    """Files grouped by run id (rotated files of one run), each group in chain order."""
    groups: dict[str, list[_FileMeta]] = {}
    for path in paths:
        meta = _read_meta(path)
        groups.setdefault(meta.run_id, []).append(meta)
    return [sorted(group, key=lambda m: (m.file_index, m.path.name)) for group in groups.values()]


@dataclass
class _Decoded:
    decisions: list[_Decision] = field(default_factory=list)
    states: list[_State] = field(default_factory=list)
    gaps: list[GapRecord] = field(default_factory=list)
    decision_log_seqs: list[int] = field(default_factory=list)  # the envelope seq of each
    state_log_seqs: list[int] = field(default_factory=list)  # the envelope seq of each
    plans: list[tuple[int, PlanRecord]] = field(default_factory=list)  # (envelope seq, record)
    seqs: list[int] = field(default_factory=list)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)  # (file, name, data)
    errors: list[tuple[str, str]] = field(default_factory=list)  # (file, message)
    messages_per_file: dict[str, tuple[int, int | None, int | None]] = field(default_factory=dict)


def _decode_files(files: Sequence[_FileMeta]) -> _Decoded:
    """One linear pass over every whole file: decisions, states, gaps, plans, seqs."""
    from mcap.records import Attachment, Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader

    out = _Decoded()
    for meta in files:
        if meta.torn or meta.error:
            continue
        channels: dict[int, str] = {}
        count, first, last = 0, None, None
        try:
            with open(meta.path, "rb") as f:
                for record in StreamReader(f, validate_crcs=False).records:
                    if isinstance(record, Message):
                        topic = channels.get(record.channel_id, "")
                        data = record.data
                        try:
                            if topic == DECISION_TOPIC:
                                env_d = _DECODE_DECISION.decode(data)
                                out.decisions.append(env_d.record)
                                out.decision_log_seqs.append(env_d.seq)
                                seq = env_d.seq
                            elif topic == STATE_TOPIC:
                                env_s = _DECODE_STATE.decode(data)
                                out.states.append(env_s.record)
                                out.state_log_seqs.append(env_s.seq)
                                seq = env_s.seq
                            elif topic == GAP_TOPIC:
                                env_g = _DECODE_GAP.decode(data)
                                out.gaps.append(env_g.record)
                                seq = env_g.seq
                            elif topic == PLAN_TOPIC:
                                env_p = _DECODE_PLAN.decode(data)
                                out.plans.append((env_p.seq, env_p.record))
                                seq = env_p.seq
                            else:
                                seq = _DECODE_SEQ.decode(data).seq
                        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                            out.errors.append(
                                (
                                    str(meta.path),
                                    f"record on {topic!r} at log time {record.log_time} does not decode: {exc}",
                                )
                            )
                            continue
                        out.seqs.append(seq)
                        count += 1
                        first = seq if first is None else first
                        last = seq
                    elif isinstance(record, Channel):
                        channels[record.id] = record.topic
                    elif isinstance(record, Attachment):
                        # every file of a run carries the plan: each copy is checked
                        out.attachments.append((str(meta.path), record.name, bytes(record.data)))
                    elif isinstance(record, DataEnd):
                        break
        except Exception as exc:
            out.errors.append((str(meta.path), f"cannot read: {type(exc).__name__}: {exc}"))
        out.messages_per_file[str(meta.path)] = (count, first, last)
    return out


# =========================================================================== one run


@dataclass
class _Findings:
    items: list[Finding] = field(default_factory=list)
    totals: dict[str, int] = field(default_factory=dict)

    def add(self, kind: FindingKind, file: str, message: str, seq: int | None = None) -> None:
        count = self.totals.get(kind, 0)
        self.totals[kind] = count + 1
        if count < MAX_FINDINGS_PER_KIND:
            self.items.append(Finding(kind=kind, file=file, seq=seq, message=message))


@dataclass
class PlotData:
    """What the plot needs from one run (plain arrays; built only with ``--plot``)."""

    title: str
    bands: tuple[Any, ...]
    state_t: FloatArray
    state_east: FloatArray
    state_north: FloatArray
    state_v: FloatArray
    state_vl: FloatArray
    state_vh: FloatArray
    plant_failed_t: FloatArray
    decision_t: FloatArray
    decision_east: FloatArray
    decision_north: FloatArray
    decision_class: npt.NDArray[np.int8]  # 0 accepted, 1 fallback, 2 unsound accept / mismatch
    ctrl_failed_t: FloatArray


def _chain_report(
    files: Sequence[_FileMeta], key: bytes | None, findings: _Findings
) -> ChainReport:
    from roverguard.gateway.decision_log import DecisionLogError, verify_runs

    keyed = any(meta.chain == CHAIN_KEYED for meta in files)
    first = str(files[0].path)
    unusable = [meta for meta in files if meta.torn or meta.error]
    if unusable:
        reason = f"{unusable[0].path}: file is torn or unreadable; chain not checked"
        findings.add("chain", str(unusable[0].path), reason)
        return ChainReport(
            status="unverified", keyed=keyed, key_given=key is not None, reason=reason
        )
    if keyed and key is None:
        reason = "the log's chain is keyed: pass --key-file to verify it"
        findings.add("chain", first, reason)
        return ChainReport(status="unverified", keyed=keyed, key_given=False, reason=reason)
    try:
        broken, ends = verify_runs([meta.path for meta in files], hmac_key=key)
    except DecisionLogError as exc:
        findings.add("chain", first, str(exc))
        return ChainReport(
            status="unverified", keyed=keyed, key_given=key is not None, reason=str(exc)
        )
    if broken is None:
        chained = all(end.metadata_chained for end in ends)
        if not chained:
            findings.add(
                "metadata-unchained",
                first,
                "metadata not chained: the run has no start record holding the hashes of its "
                "metadata and attachments (a log from before start records), so its config "
                "and plan attachment are unverified (the /plan records still vouch for the plan)",
            )
        return ChainReport(
            status="intact",
            keyed=keyed,
            key_given=key is not None,
            closed=all(end.closed for end in ends),
            metadata_chained=chained,
        )
    following, consistent, breaks = _after_break(files, broken.file, broken.position, key)
    message = (
        f"{broken}; {following} records follow, {consistent} of them chain onto their "
        f"stored predecessor"
        + (f", further breaks at seq {', '.join(map(str, breaks))}" if breaks else "")
    )
    if not keyed:
        message += " (unkeyed chain)"
    findings.add("chain", broken.file, message, broken.seq)
    return ChainReport(
        status="broken",
        keyed=keyed,
        key_given=key is not None,
        break_seq=broken.seq,
        break_topic=broken.topic,
        break_file=broken.file,
        break_position=broken.position,
        reason=broken.reason,
        following_records=following,
        following_consistent=consistent,
        following_breaks=breaks,
    )


def _after_break(
    files: Sequence[_FileMeta], file: str, position: int, key: bytes | None
) -> tuple[int, int, list[int]]:
    """What follows the first broken link: records after it, how many chain onto the
    link stored in their predecessor (so an isolated alteration shows as one break),
    and the seqs of the first further breaks."""
    from mcap.records import Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader
    from roverguard.gateway.decision_log import chain_link
    from roverguard.schemas.log import Envelope

    decoder = msgspec.json.Decoder(Envelope[msgspec.Raw])
    secret = key or b""
    started = False
    previous: bytes | None = None
    following = consistent = 0
    breaks: list[int] = []
    for meta in files:
        if not started and str(meta.path) != file:
            continue
        channels: dict[int, str] = {}
        index = -1
        with open(meta.path, "rb") as f:
            for record in StreamReader(f, validate_crcs=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, DataEnd):
                    break
                elif isinstance(record, Message):
                    index += 1
                    if not started:
                        if index < position:
                            continue
                        started = True
                    try:
                        env = decoder.decode(record.data)
                        stored = bytes.fromhex(env.link)
                    except (msgspec.DecodeError, ValueError):
                        previous = None
                        continue
                    if previous is not None:
                        following += 1
                        topic = channels.get(record.channel_id, "")
                        link = chain_link(
                            previous, env.seq, record.log_time, topic, bytes(env.record), secret
                        )
                        if link == stored:
                            consistent += 1
                        elif len(breaks) < 10:
                            breaks.append(env.seq)
                    previous = stored
    return following, consistent, breaks


def _gap_report(files: Sequence[_FileMeta], decoded: _Decoded, findings: _Findings) -> GapReport:
    seqs = np.unique(np.asarray(decoded.seqs, dtype=np.int64))
    holes: list[tuple[int, int]] = []
    if len(seqs):
        if files[0].file_index == 0 and seqs[0] > 0:
            holes.append((0, int(seqs[0]) - 1))
        jumps = np.flatnonzero(np.diff(seqs) > 1)
        holes.extend((int(seqs[j]) + 1, int(seqs[j + 1]) - 1) for j in jumps)
    declared = sorted({tuple(r) for gap in decoded.gaps for r in gap.missing})
    declared_pairs = [(int(a), int(b)) for a, b in declared]

    def covered(hole: tuple[int, int]) -> bool:
        return any(a <= hole[0] and hole[1] <= b for a, b in declared_pairs)

    undeclared = [hole for hole in holes if not covered(hole)]
    first = str(files[0].path)
    for a, b in holes:
        status = "declared by a gap record" if covered((a, b)) else "NOT declared by any gap record"
        findings.add("gap", first, f"seqs {a}..{b} missing ({b - a + 1} records), {status}", a)
    for gap in decoded.gaps:
        if not holes:
            findings.add(
                "gap", first, f"gap record declares {gap.count} dropped records {gap.missing}"
            )
    indexes = [meta.file_index for meta in files]
    expected = set(range(0, max(indexes) + 1))
    for missing in sorted(expected - set(indexes)):
        findings.add(
            "missing-file",
            first,
            f"rotated file {missing} of run {files[0].run_id} is not among the files given",
        )
    return GapReport(
        holes=holes,
        declared=declared_pairs,
        undeclared=undeclared,
        gap_records=len(decoded.gaps),
        missing=sum(b - a + 1 for a, b in holes),
    )


def _run_config(
    run_meta: Mapping[str, str], findings: _Findings, first: str
) -> EngineConfig | None:
    """The engine section of the config the service records in META_RUN (chained by the
    run's start record when the log has one), as the engine read it: absent keys take
    their defaults, as the engine's loader gives them."""
    import json

    text = run_meta.get("config", "")
    if not text:
        findings.add(
            "config",
            first,
            "the log's run metadata holds no config: the audit "
            "cannot know the engine's rules (ages, skew, policy, speed cap)",
        )
        return None
    try:
        config = json.loads(text)
        engine = config.get("engine") if isinstance(config, dict) else None
        return msgspec.convert(engine, EngineConfig)
    except (ValueError, msgspec.ValidationError, TypeError) as exc:
        findings.add(
            "config", first, f"the log's config does not decode as an engine config: {exc}"
        )
        return None


@dataclass
class _Context:
    """What the audit derives for one decision from the log, independently of the
    engine's record: the replayed current waypoint, the box the logged inputs imply
    toward it, whether the state was stale, and the last accepted curvature before it."""

    current: str | None = None
    box: ImpliedBox | None = None
    # Under the rule "predicted", one box per part the engine checked (the logged
    # parts, else its one box), rebuilt by the audit: the command must pass on each.
    boxes: tuple[ImpliedBox, ...] = ()
    # The rule cannot apply to what the log holds (no command certainly in force at
    # the measurement): the engine's "predicted" box has no basis.
    unfounded: bool = False
    stale: bool | None = None
    last_k: float = 0.0
    waypoint_known: bool = False


def _contexts(
    decisions: Sequence[_Decision],
    plans: Sequence[_PlanInForce],
    currents: Sequence[str | None],
    config: EngineConfig | None,
) -> list[_Context]:
    """One context per decision (see :class:`_Context`), in decision order."""
    skew_ns = seconds_to_ns(config.max_clock_skew_s) if config else 0
    actuation_ns = seconds_to_ns(config.actuation_bound_s) if config else 0
    times: list[int] = []
    curvatures: list[float] = []
    history: list[PlantCommand] = []
    last_k = 0.0
    out: list[_Context] = []
    for i, d in enumerate(decisions):
        ctx = _Context(current=currents[i], last_k=last_k)
        sample = d.state
        if sample is not None and d.state_received_mono_ns is not None:
            if config is not None:
                # The engine's staleness rule (Engine._state_fresh).
                ctx.stale = (
                    d.decided_mono_ns - d.state_received_mono_ns > config.max_state_age_s * 1e9
                    or d.decided_wall_ns - sample.stamp_ns
                    > (config.max_state_age_s + config.max_clock_skew_s) * 1e9
                )
            plan = plans[i].plan
            if plan is not None and ctx.current is not None:
                try:
                    wp = plan.waypoint(ctx.current)
                except KeyError:
                    wp = None
                if wp is not None:
                    ctx.waypoint_known = True
                    since = measurement_ns(
                        stamp_ns=sample.stamp_ns,
                        stamp_err_ns=sample.stamp_err_ns,
                        received_mono_ns=d.state_received_mono_ns,
                        decided_mono_ns=d.decided_mono_ns,
                        decided_wall_ns=d.decided_wall_ns,
                        max_clock_skew_ns=skew_ns,
                    )
                    kappa = curvature_in_force(times, curvatures, since, len(times), d.params.eps)
                    # What the sample and the decision's clocks say, for either rule.
                    inputs = dict(
                        wp_east=wp.east,
                        wp_north=wp.north,
                        east=sample.east,
                        north=sample.north,
                        psi=sample.psi,
                        v=sample.v,
                        pos_err=sample.pos_err,
                        v_err=sample.v_err,
                        stamp_ns=sample.stamp_ns,
                        stamp_err_ns=sample.stamp_err_ns,
                        received_mono_ns=d.state_received_mono_ns,
                        decided_mono_ns=d.decided_mono_ns,
                        decided_wall_ns=d.decided_wall_ns,
                        max_clock_skew_ns=skew_ns,
                        actuation_bound_ns=actuation_ns,
                    )
                    logged = d.relative
                    rebuilt: list[ImpliedBox | None] = []
                    if logged is not None and logged.rule == "predicted" and config is not None:
                        rebuilt = [
                            predicted_part(
                                **inputs,
                                T=d.params.T,
                                deviation_mps=config.model_deviation_mps,
                                deviation_mps2=config.model_deviation_mps2,
                                history=history,
                                split=part.split,
                            )
                            for part in d.relative_parts or (logged,)
                        ]
                    if rebuilt and all(b is not None for b in rebuilt):
                        ctx.boxes = tuple(b for b in rebuilt if b is not None)
                        ctx.box = ctx.boxes[0]
                    else:
                        ctx.unfounded = bool(rebuilt)
                        ctx.box = implied_box(
                            **inputs,
                            A=d.params.A,
                            B=d.params.B,
                            kappa=kappa,
                        )
        out.append(ctx)
        cmd = d.command
        if cmd is not None:
            times.append(d.decided_mono_ns)
            curvatures.append(abs(cmd.k))
            history.append(PlantCommand(d.decided_mono_ns, cmd.k, cmd.a))
            if d.outcome == "accepted":
                last_k = cmd.k
    return out


@dataclass
class _Reverified:
    report: ReverifyReport
    monitored: list[int]  # indices into decisions
    ok: BoolArray  # recomputed verdict per monitored row
    unsound: set[int]  # decision indices
    clause_failures: dict[str, int]
    projected_ok: dict[int, bool]  # decision index -> its projected command passed


def _reverify(
    decisions: Sequence[_Decision],
    contexts: Sequence[_Context],
    plans: Sequence[_PlanInForce],
    findings: _Findings,
    file: str,
) -> _Reverified:
    """Recompute the controller monitor (ModelPlex's, audit_kyx) for every decision the
    engine ran it on, and for every projected fallback.

    Accepted decisions and projected fallbacks must pass on the box the logged inputs
    imply (audit_box) toward the replayed current waypoint, for the command as sent
    (k and a after any speed cap): failing is an unsound accept (a bad command for a
    projection), undecided is reported as such. The logged box must hold the implied
    one (else the engine under-widened: input-mismatch). Rejected decisions are
    recomputed on their logged box (for Table II and "rejected-but-admissible")."""
    started = time.perf_counter()
    monitor = ctrl_monitor()
    names = monitor.names
    must: list[int] = []  # decision indices whose command must pass
    info: list[int] = []  # monitor-rejected decisions (recomputed on their logged box)
    unverifiable: list[int] = []
    unsound: set[int] = set()
    narrow = rebuilt = 0
    for i, d in enumerate(decisions):
        checked = d.relative is not None and d.setpoint is not None
        ctx = contexts[i]
        if ctx.unfounded and d.relative is not None:
            narrow += 1
            findings.add(
                "input-mismatch",
                file,
                f"decision {d.seq}: its box is marked predicted along the commands in force, "
                "but the log holds no command certainly in force when its state was measured "
                "(or one outlived its valid_until): the prediction has no basis",
                d.seq,
            )
        logged_parts = d.relative_parts or ((d.relative,) if d.relative is not None else ())
        pairs = (
            list(zip(logged_parts, ctx.boxes, strict=False))
            if ctx.boxes
            else ([(d.relative, ctx.box)] if ctx.box is not None and d.relative is not None else [])
        )
        for r, implied in pairs:
            cut = contains((r.x, r.y, r.v, r.dxy, r.dv), implied)
            if cut:
                narrow += 1
                findings.add(
                    "input-mismatch",
                    file,
                    f"decision {d.seq}: the logged relative box {r} is narrower ({cut}) than "
                    f"the box its logged state, clocks and config imply toward waypoint "
                    f"{ctx.current!r} (centre x={implied.x!r}, y={implied.y!r}, v={implied.v!r}, "
                    f"dxy={implied.dxy!r}, dv={implied.dv!r}, age {implied.age_ns} ns, "
                    f"kappa {implied.kappa!r}): the engine under-widened",
                    d.seq,
                )
                break
        if d.outcome == "accepted":
            (must if checked else unverifiable).append(i)
        elif d.command is not None and d.command.reason == "projected" and checked:
            must.append(i)
        elif checked and d.verdict is not None:
            info.append(i)
    for i in unverifiable:
        d = decisions[i]
        unsound.add(i)
        findings.add(
            "unsound-accept",
            file,
            f"decision {d.seq} ({d.kind}) recorded as accepted without the inputs the monitor "
            "needs (relative box and setpoint): it cannot have been checked",
            d.seq,
        )
    monitored = must + info
    n = len(monitored)
    ok = np.zeros(n, dtype=bool)
    is_must = np.zeros(n, dtype=bool)
    is_must[: len(must)] = True
    clause_failures = dict.fromkeys(names, 0)
    exact_rows = points = mismatches = undecided_total = 0
    projected_ok: dict[int, bool] = {}
    by_params: dict[_Params, list[int]] = {}
    for j, i in enumerate(monitored):
        by_params.setdefault(decisions[i].params, []).append(j)
    for params, rows in by_params.items():
        boxes: list[ImpliedBox] = []
        vl: list[float] = []
        vh: list[float] = []
        k: list[float] = []
        a: list[float] = []
        starts: list[int] = []  # each decision's first row (a decision has one per part)
        for j in rows:
            i = monitored[j]
            d, ctx = decisions[i], contexts[i]
            relative, s, cmd = d.relative, d.setpoint, d.command
            assert relative is not None and s is not None
            parts: tuple[ImpliedBox, ...] = ()
            if is_must[j]:
                parts = ctx.boxes or ((ctx.box,) if ctx.box is not None else ())
            limits = _limits(plans[i], ctx.current) if parts else None
            if not parts:
                parts = (_logged_box(relative),)  # no plan to rebuild it from, or a rejection
            else:
                rebuilt += 1
            sent = cmd if cmd is not None and is_must[j] else None
            starts.append(len(boxes))
            for box in parts:
                boxes.append(box)
                vl.append(relative.vl if limits is None else limits[0])
                vh.append(relative.vh if limits is None else limits[1])
                k.append(s.k if sent is None else sent.k)
                a.append(s.a if sent is None else sent.a)
        x_lo = [b.x_lo for b in boxes]
        x_hi = [b.x_hi for b in boxes]
        y_lo = [b.y_lo for b in boxes]
        y_hi = [b.y_hi for b in boxes]
        v_lo = [b.v_lo for b in boxes]
        v_hi = [b.v_hi for b in boxes]

        def col(values: list[float]) -> FloatArray:
            return np.fromiter(values, dtype=np.float64, count=len(values))

        lo = {
            "x": col(x_lo),
            "y": col(y_lo),
            "v": col(v_lo),
            "k": col(k),
            "a": col(a),
            "vl": col(vl),
            "vh": col(vh),
        }
        hi = {"x": col(x_hi), "y": col(y_hi), "v": col(v_hi)}
        constants = {"A": params.A, "B": params.B, "T": params.T, "eps": params.eps}
        result = check_rows(monitor, constants, lo, hi)
        exact_rows += result.exact_rows
        points += int(np.count_nonzero((lo["x"] == hi["x"]) & (lo["v"] == hi["v"])))
        if len(boxes) != len(rows):  # parts: a decision holds where all its rows hold
            index = np.asarray(starts, dtype=np.intp)
            holds = np.logical_and.reduceat(result.holds, index, axis=1)
            fails = np.logical_or.reduceat(result.fails, index, axis=1)
            result = RowVerdicts(result.clause_names, holds, fails, result.exact_rows)
        row_ok = result.ok
        ok[rows] = row_ok
        any_fails = np.any(result.fails, axis=0)
        for c, name in enumerate(names):
            clause_failures[name] += int(np.count_nonzero(~result.holds[c]))
        for local, j in enumerate(rows):
            i = monitored[j]
            d = decisions[i]
            if not is_must[j]:
                if row_ok[local]:
                    mismatches += 1
                    findings.add(
                        "verdict-mismatch",
                        file,
                        f"decision {d.seq}: recorded as rejected by the monitor, but its recorded "
                        f"inputs pass it (recorded failed: {d.verdict.failed if d.verdict else ()})",
                        d.seq,
                    )
                continue
            projected = d.outcome != "accepted"
            if projected:
                projected_ok[i] = bool(row_ok[local])
                continue  # judged with the commands
            if row_ok[local]:
                continue
            if not any_fails[local]:
                undecided_total += 1
                open_ = [
                    name
                    for c, name in enumerate(names)
                    if not result.holds[c, local] and not result.fails[c, local]
                ]
                findings.add(
                    "undecided",
                    file,
                    f"decision {d.seq}: accepted, and the audit's sound evaluation of the "
                    f"controller monitor can neither show that it holds on the box the logged "
                    f"inputs imply nor that it fails (undecided: {', '.join(open_)})",
                    d.seq,
                )
                continue
            failed = [name for c, name in enumerate(names) if result.fails[c, local]]
            unsound.add(i)
            cmd = d.command
            findings.add(
                "unsound-accept",
                file,
                f"decision {d.seq}: recorded as accepted, but the controller monitor "
                f"(KeYmaera X's) rejects the command as sent (k={cmd.k if cmd else None}, "
                f"a={cmd.a if cmd else None}) on the box its logged inputs imply "
                f"(failed: {', '.join(failed)}; logged relative={d.relative})",
                d.seq,
            )
    report = ReverifyReport(
        checked=n,
        points=points,
        boxes=n - points,
        exact_rows=exact_rows,
        box_rows_rechecked=0,
        unsound_accepts=len(unsound),
        unverifiable_accepts=len(unverifiable),
        rejected_but_admissible=mismatches,
        verify_s=time.perf_counter() - started,
        undecided=undecided_total,
        rebuilt=rebuilt,
        narrow_boxes=narrow,
        monitor_sha256=monitor.sha256,
    )
    return _Reverified(report, monitored, ok, unsound, clause_failures, projected_ok)


def _limits(in_force: _PlanInForce, waypoint: str | None) -> tuple[float, float] | None:
    """[vl, vh] of a waypoint of the plan in force (None if unknown)."""
    if in_force.plan is None or waypoint is None:
        return None
    try:
        wp = in_force.plan.waypoint(waypoint)
    except KeyError:
        return None
    return (wp.vl, wp.vh)


def _check_commands(
    decisions: Sequence[_Decision],
    contexts: Sequence[_Context],
    plans: Sequence[_PlanInForce],
    config: EngineConfig | None,
    projected_ok: Mapping[int, bool],
    findings: _Findings,
    file: str,
) -> tuple[CommandReport, set[int]]:
    """Every field an actuator reads (audit_commands' rules) against the accepted
    setpoint or the fallback the model prescribes at that time, each derived by the
    audit from the logged inputs. A fallback whose box cannot be rebuilt (no usable
    plan) went out all the same: "unchecked-command", which fails too."""
    cap = config.speed_cap_mps if config is not None else 0.0
    policy = config.fallback_policy if config is not None else None
    commands = [d.command for d in decisions if d.command is not None]
    # The engine fills v_basis (the execution contract) unless it predates it.
    contract = any(c.v_basis is not None and c.v_basis > 0.0 for c in commands)
    if not contract and commands:
        findings.add(
            "contract",
            file,
            "every command has v_basis = 0: the engine that wrote this log predates the "
            "execution contract (a speed profile from v_basis); v_target is checked against "
            "the box's speeds instead",
        )
    accepted_checked = fallback_checked = unchecked = 0
    by_reason: dict[str, int] = {}
    by_field: dict[str, int] = {}
    unchecked_by_cause: dict[str, int] = {}
    bad: set[int] = set()
    steer_rows: list[tuple[int, _Params, ImpliedBox, float]] = []

    def mismatch(i: int, d: _Decision, field_name: str, why: str) -> None:
        bad.add(i)
        by_field[field_name] = by_field.get(field_name, 0) + 1
        findings.add("command-mismatch", file, f"decision {d.seq}: {field_name}: {why}", d.seq)

    for i, d in enumerate(decisions):
        cmd, ctx, p = d.command, contexts[i], d.params
        if cmd is None:
            mismatch(i, d, "command", "no command was recorded for this decision")
            continue
        t_ns = round(Fraction(p.T) * 1_000_000_000)
        # -- every command: its clock, validity and waypoint
        if cmd.decided_ns is not None and cmd.decided_ns != d.decided_mono_ns:
            mismatch(
                i, d, "decided_ns", f"{cmd.decided_ns}, the decision was at {d.decided_mono_ns}"
            )
        if cmd.valid_until_ns is not None and not (
            d.decided_mono_ns < cmd.valid_until_ns <= d.decided_mono_ns + t_ns
        ):
            mismatch(
                i,
                d,
                "valid_until_ns",
                f"{cmd.valid_until_ns} is not within T = {t_ns} ns after the decision "
                f"({d.decided_mono_ns}): the actuator would use it past the next decision due",
            )
        if cmd.valid_until_wall_ns is not None and not (
            d.decided_wall_ns < cmd.valid_until_wall_ns <= d.decided_wall_ns + t_ns
        ):
            mismatch(
                i,
                d,
                "valid_until_wall_ns",
                f"{cmd.valid_until_wall_ns} is not within T = {t_ns} ns after the decision "
                f"({d.decided_wall_ns})",
            )
        if ctx.current is not None and cmd.waypoint != ctx.current:
            findings.add(
                "progress",
                file,
                f"decision {d.seq}: the command heads for waypoint {cmd.waypoint!r}, but the "
                f"plan's current waypoint (replayed from the logged states) is {ctx.current!r}",
                d.seq,
            )
            bad.add(i)
            by_field["waypoint"] = by_field.get("waypoint", 0) + 1
        logged = d.relative if d.setpoint is not None else None
        box = ctx.box
        if box is None and logged is not None:
            # No plan to rebuild it from: the box the engine checked, as logged.
            box = _logged_box(logged)
        v_basis = cmd.v_basis if cmd.v_basis is not None else 0.0
        # -- v_target: the profile's end
        if contract and not close(cmd.v_target, profile_end(v_basis, cmd.a, p.T)):
            mismatch(
                i,
                d,
                "v_target",
                f"{cmd.v_target!r}, but the profile from v_basis {v_basis!r} at a {cmd.a!r} "
                f"ends at {profile_end(v_basis, cmd.a, p.T)!r} after T",
            )
        elif not contract:
            speeds = box if box is not None else None
            if speeds is not None and not (
                profile_end(speeds.v_lo, cmd.a, p.T) - 1e-9
                <= cmd.v_target
                <= profile_end(speeds.v_hi, cmd.a, p.T) + 1e-9
            ):
                mismatch(
                    i,
                    d,
                    "v_target",
                    f"{cmd.v_target!r} is not max(0, v + a T) for any speed v in "
                    f"[{speeds.v_lo!r}, {speeds.v_hi!r}] the logged inputs allow",
                )

        if d.outcome == "accepted":
            accepted_checked += 1
            s = d.setpoint
            if s is None or cmd.source != "accepted":
                mismatch(i, d, "source", f"accepted, but the command sent was {cmd.source}")
                continue
            if cmd.k != s.k:
                mismatch(i, d, "k", f"{cmd.k!r}, the accepted setpoint's k is {s.k!r}")
            if cmd.a != s.a and not (
                capped(s.a, v_basis, cap, p.T)
                and -p.B <= cmd.a < s.a
                and close(v_basis + cmd.a * p.T, cap, 64)
            ):
                mismatch(
                    i,
                    d,
                    "a",
                    f"{cmd.a!r}, the accepted setpoint's a is {s.a!r}"
                    + (f" (speed cap {cap} m/s)" if cap > 0.0 else ""),
                )
            if (
                contract
                and box is not None
                and not (
                    box.v_lo - 1e-12 * (1 + box.v_lo)
                    <= v_basis
                    <= box.v_hi + 1e-12 * (1 + box.v_hi)
                )
            ):
                mismatch(
                    i,
                    d,
                    "v_basis",
                    f"{v_basis!r} is not a speed of the box the monitor accepted "
                    f"([{box.v_lo!r}, {box.v_hi!r}])",
                )
            continue

        by_reason[cmd.reason] = by_reason.get(cmd.reason, 0) + 1
        fallback_checked += 1
        if cmd.source != "fallback":
            mismatch(i, d, "source", f"rejected, but the command sent was {cmd.source}")
            continue
        reason = cmd.reason
        if d.state is None:
            if (reason, cmd.k, cmd.a) != ("brake-blind", 0.0, -p.B) or v_basis != 0.0:
                mismatch(
                    i,
                    d,
                    "fallback",
                    f"no state: the fallback is brake-blind k=0, a={-p.B!r}, v_basis=0; sent "
                    f"{reason} k={cmd.k!r}, a={cmd.a!r}, v_basis={v_basis!r}",
                )
            continue
        if box is None:
            in_force = plans[i]
            cause = in_force.cause or "unknown-waypoint"
            why = in_force.why or f"waypoint {ctx.current!r} is not in the plan in force"
            if reason == "brake-stale" and cmd.a == -p.B and cmd.k == ctx.last_k:
                continue  # needs no plan: a = -B with the last accepted k
            unchecked += 1
            unchecked_by_cause[cause] = unchecked_by_cause.get(cause, 0) + 1
            findings.add(
                "unchecked-command",
                file,
                f"decision {d.seq}: the {cmd.source} {reason} command (k={cmd.k!r}, "
                f"a={cmd.a!r}) went out, but the fallback the model defines cannot be "
                f"recomputed to check it: {why}",
                d.seq,
            )
            continue
        # The highest speed the rover may have: the implied box's, or the logged box's
        # when the engine checked a wider one.
        v_top = box.v_hi
        if logged is not None:
            v_top = max(v_top, math.nextafter(logged.v + logged.dv, math.inf))
        tol = 1e-12 * (1.0 + box.v_hi)
        # A brake's speed profile starts at or below the lowest speed the rover may have
        # (a speed-target actuator is never sent a target above its speed while braking).
        if contract and not (0.0 <= v_basis <= box.v_lo + tol):
            mismatch(
                i,
                d,
                "v_basis",
                f"{v_basis!r}: a brake's profile starts at or below the lowest speed the "
                f"rover may have, {box.v_lo!r} by the logged inputs",
            )
        basis = v_top
        if reason == "brake-stale" or ctx.stale is True:
            if reason != "brake-stale" or ctx.stale is False:
                mismatch(
                    i,
                    d,
                    "fallback",
                    f"{reason}, but the state was {'stale' if ctx.stale else 'fresh'} by the "
                    "engine's rule (received or measured longer ago than max_state_age_s)",
                )
            elif cmd.a != -p.B or cmd.k != ctx.last_k:
                mismatch(
                    i,
                    d,
                    "fallback",
                    f"brake-stale is a = {-p.B!r} with the last accepted k {ctx.last_k!r}; "
                    f"sent k={cmd.k!r}, a={cmd.a!r}",
                )
            continue
        if reason == "projected":
            s = d.setpoint
            if policy != "project":
                mismatch(i, d, "fallback", f"projected, but the chained policy is {policy!r}")
            elif s is None or cmd.k != s.k:
                mismatch(i, d, "k", "a projection keeps the setpoint's k")
            elif not projected_ok.get(i, False):
                mismatch(
                    i,
                    d,
                    "a",
                    f"projected a={cmd.a!r} does not pass the controller monitor on the box "
                    "the logged inputs imply",
                )
            continue
        expected_a = fallback_acceleration(basis, p.B, p.T)
        # The engine brakes for the highest speed of the box it checked, which holds the
        # audit's (between the two, the model's a is between theirs); within a few ulps:
        # the same real bound, rounded in its own order.
        gentlest = fallback_acceleration(box.v_hi, p.B, p.T)
        within = expected_a <= cmd.a <= gentlest
        if not (-p.B <= cmd.a <= 0.0 and (within or close(cmd.a, expected_a))):
            mismatch(
                i,
                d,
                "a",
                f"{reason} a={cmd.a!r}, the model's fallback for the highest speed "
                f"{basis!r} is max(-B, -v/T) = {expected_a!r}",
            )
        if reason == "brake-hold":
            if cmd.k != ctx.last_k:
                mismatch(
                    i, d, "k", f"brake-hold k={cmd.k!r}, the last accepted k is {ctx.last_k!r}"
                )
        elif reason == "brake-steer":
            k_stars = {steering_curvature(box.x, box.y)}
            if logged is not None:
                k_stars.add(steering_curvature(logged.x, logged.y))
            if cmd.k not in k_stars or box.x <= 0.0:
                mismatch(
                    i,
                    d,
                    "k",
                    f"brake-steer k={cmd.k!r} is not the arc through the waypoint "
                    f"k* = 2y/(x^2+y^2) = {sorted(k_stars)} (x = {box.x!r})",
                )
            else:
                # On each part the engine checked when it split the box, else the box.
                for part in ctx.boxes or (box,):
                    steer_rows.append((i, p, part, cmd.k))
        else:
            mismatch(i, d, "fallback", f"unknown fallback reason {reason!r}")
    # Steering must keep Ann on the whole box (docs/model.md "Fallback"), by the audit's own
    # monitor: all such rows at once.
    groups: dict[_Params, list[tuple[int, ImpliedBox, float]]] = {}
    for i, p, box, k in steer_rows:
        groups.setdefault(p, []).append((i, box, k))
    for p, items in groups.items():
        lo = {
            "x": np.array([b.x_lo for _, b, _ in items]),
            "y": np.array([b.y_lo for _, b, _ in items]),
            "k": np.array([k for _, _, k in items]),
        }
        hi = {
            "x": np.array([b.x_hi for _, b, _ in items]),
            "y": np.array([b.y_hi for _, b, _ in items]),
        }
        constants = {"A": p.A, "B": p.B, "T": p.T, "eps": p.eps}
        result = check_rows(ctrl_monitor(), constants, lo, hi, clauses=("Ann",))
        for (i, _, k), holds in zip(items, result.ok, strict=True):
            if not holds:
                mismatch(
                    i,
                    decisions[i],
                    "k",
                    f"brake-steer k={k!r} does not keep Ann on the box the logged inputs "
                    "imply: the fallback must hold the last accepted k instead",
                )
    report = CommandReport(
        accepted_checked=accepted_checked,
        fallback_checked=fallback_checked,
        mismatches=len(bad),
        unchecked=unchecked,
        unchecked_by_cause=unchecked_by_cause,
        by_reason=by_reason,
        by_field=by_field,
    )
    return report, bad


def _logged_box(r: RelativeBox) -> ImpliedBox:
    """A logged relative box in the shape of an implied one (bounds one ulp outward)."""
    return ImpliedBox(
        x=r.x,
        y=r.y,
        v=r.v,
        dxy=r.dxy,
        dv=r.dv,
        x_lo=math.nextafter(r.x - r.dxy, -math.inf),
        x_hi=math.nextafter(r.x + r.dxy, math.inf),
        y_lo=math.nextafter(r.y - r.dxy, -math.inf),
        y_hi=math.nextafter(r.y + r.dxy, math.inf),
        v_lo=max(0.0, math.nextafter(r.v - r.dv, -math.inf)) if r.dv > 0.0 else r.v,
        v_hi=math.nextafter(r.v + r.dv, math.inf) if r.dv > 0.0 else r.v,
        age_ns=round(r.age_s * 1e9),
        kappa=r.kappa,
    )


def _check_params(
    decisions: Sequence[_Decision], config: EngineConfig | None, findings: _Findings, file: str
) -> None:
    """Every decision was made with the config's parameters (A, B, T, eps)."""
    if config is None:
        return
    expected = _Params(
        A=config.params.A, B=config.params.B, T=config.params.T, eps=config.params.eps
    )
    for d in decisions:
        if d.params != expected:
            findings.add(
                "config",
                file,
                f"decision {d.seq}: decided with params {d.params}, the run's config says "
                f"{expected}",
                d.seq,
            )


def _timing(
    decisions: Sequence[_Decision], findings: _Findings, file: str
) -> tuple[TimingReport, float]:
    """Intervals between decisions against T, ages, watchdog, clocks; and the time spent
    under a fallback command (each counted until the next decision, at most T)."""
    if not decisions:
        return TimingReport(), 0.0
    mono = np.fromiter((d.decided_mono_ns for d in decisions), dtype=np.int64, count=len(decisions))
    wall = np.fromiter((d.decided_wall_ns for d in decisions), dtype=np.int64, count=len(decisions))
    t_ns = np.fromiter(
        (round(d.params.T * 1e9) for d in decisions), dtype=np.int64, count=len(decisions)
    )
    dm = np.diff(mono)
    dw = np.diff(wall)
    breaches = np.flatnonzero(dm > t_ns[1:])
    for j in map(int, breaches):
        d = decisions[j + 1]
        findings.add(
            "T-breach",
            file,
            f"decision {d.seq} came {dm[j] / 1e9:.4f} s after decision {decisions[j].seq}, "
            f"more than T = {d.params.T} s (the model assumes a decision at least every T)",
            d.seq,
        )
    for j in map(int, np.flatnonzero(dm < 0)):
        findings.add(
            "clock",
            file,
            f"monotonic clock went backwards before decision {decisions[j + 1].seq}",
            decisions[j + 1].seq,
        )
    for j in map(int, np.flatnonzero(dw < 0)):
        findings.add(
            "clock",
            file,
            f"wall clock went backwards by {-dw[j] / 1e9:.4f} s before decision {decisions[j + 1].seq}",
            decisions[j + 1].seq,
        )
    disagree = np.abs(dw - dm)
    bad = np.flatnonzero(disagree > CLOCK_DISAGREEMENT_S * 1e9)
    for j in map(int, bad):
        findings.add(
            "clock",
            file,
            f"wall and monotonic time disagree by {disagree[j] / 1e9:.4f} s between decisions "
            f"{decisions[j].seq} and {decisions[j + 1].seq}",
            decisions[j + 1].seq,
        )
    setpoint_ages = [
        d.decided_wall_ns - d.setpoint.stamp_ns for d in decisions if d.setpoint is not None
    ]
    state_ages = [
        d.decided_mono_ns - d.state_received_mono_ns
        for d in decisions
        if d.state_received_mono_ns is not None
    ]
    fallback = np.fromiter(
        (d.outcome != "accepted" for d in decisions), dtype=bool, count=len(decisions)
    )
    held = np.minimum(np.append(dm, t_ns[-1]), t_ns).clip(min=0)
    fallback_time = float(held[fallback].sum()) / 1e9
    report = TimingReport(
        T_s=decisions[-1].params.T,
        max_interval_s=float(dm.max()) / 1e9 if len(dm) else 0.0,
        T_breaches=len(breaches),
        max_setpoint_age_s=max(setpoint_ages) / 1e9 if setpoint_ages else None,
        max_state_age_s=max(state_ages) / 1e9 if state_ages else None,
        watchdog_fallbacks=sum(1 for d in decisions if d.kind == "watchdog"),
        mono_backwards=int(np.count_nonzero(dm < 0)),
        wall_backwards=int(np.count_nonzero(dw < 0)),
        clock_disagreements=len(bad),
        max_clock_disagreement_s=float(disagree.max()) / 1e9 if len(disagree) else 0.0,
    )
    return report, fallback_time


def _finish_stats(stats: Stats) -> Stats:
    """Shares from counts (so summed stats get their shares recomputed)."""

    def pct(part: float, whole: float) -> float:
        return min(100.0, 100.0 * part / whole) if whole else 0.0

    return msgspec.structs.replace(
        stats,
        accepted_pct=pct(stats.accepted, stats.decisions),
        ctrl_failures_pct=pct(stats.ctrl_failures, stats.decisions),
        plant_failures_pct=pct(stats.plant_failures, stats.plant_checks),
        fallback_time_pct=pct(stats.fallback_time_s, stats.duration_s),
        average_speed=stats.speed_sum / stats.speed_samples if stats.speed_samples else 0.0,
    )


def _add_stats(a: Stats, b: Stats) -> Stats:
    clauses = dict(a.clause_failures)
    for name, count in b.clause_failures.items():
        clauses[name] = clauses.get(name, 0) + count
    return _finish_stats(
        Stats(
            decisions=a.decisions + b.decisions,
            accepted=a.accepted + b.accepted,
            ctrl_failures=a.ctrl_failures + b.ctrl_failures,
            plant_checks=a.plant_checks + b.plant_checks,
            plant_failures=a.plant_failures + b.plant_failures,
            duration_s=a.duration_s + b.duration_s,
            fallback_time_s=a.fallback_time_s + b.fallback_time_s,
            speed_sum=a.speed_sum + b.speed_sum,
            speed_samples=a.speed_samples + b.speed_samples,
            waypoints_reached=a.waypoints_reached + b.waypoints_reached,
            clause_failures=clauses,
        )
    )


@dataclass(frozen=True)
class _PlanInForce:
    """The plan the engine used for the decisions logged from envelope seq ``from_seq``
    on (up to the next /plan record): ``plan`` when the log holds content that matches
    the /plan record's sha256 and parses, else None and ``why`` says what is missing."""

    from_seq: int
    record: PlanRecord | None
    plan: Any
    why: str = ""
    cause: str = ""  # short key of ``why`` for CommandReport.unchecked_by_cause


def _is_plan_name(name: str, records: Sequence[tuple[int, PlanRecord]]) -> bool:
    return name.rsplit(".", 1)[-1].lower() in ("toml", "json") or any(
        Path(r.source).name == name for _, r in records
    )


def _resolve_plans(decoded: _Decoded, findings: _Findings, first: str) -> list[_PlanInForce]:
    """The plans in force over the run, in log order, each checked against its /plan
    record: the attachment's sha256 must be the one recorded (attachments are outside
    the hash chain; the /plan record is inside it), and it must parse as the plan the
    record describes. Any plan-like attachment that fails this is a "plan" finding and
    is not used; a plan swapped in at run time whose content is not in the log is a
    "plan-unavailable" finding (its decisions' fallbacks cannot be recomputed)."""
    import hashlib

    from roverguard.gateway.plan import PlanError, plan_from_bytes

    records = sorted(decoded.plans, key=lambda p: p[0])
    recorded = {r.sha256: (seq, r) for seq, r in reversed(records)}  # first record per hash
    parsed: dict[str, Any] = {}  # sha256 -> Plan, for content matching a record
    failed: dict[str, str] = {}  # sha256 -> why its attachment is unusable
    altered: set[str] = set()  # attachment names whose content differs from the record
    for file, name, data in decoded.attachments:
        if not _is_plan_name(name, records):
            continue  # not a plan (the gateway attaches only its plan)
        digest = hashlib.sha256(data).hexdigest()
        if not records:
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} (sha256 {digest}) is not vouched for: the "
                "log has no /plan record to check it against; the audit does not use it",
            )
            continue
        if digest not in recorded:
            altered.add(name)
            named = [(seq, r) for seq, r in records if Path(r.source).name == name]
            seq, expected = (named or records)[0]
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} does not match the /plan record at seq "
                f"{seq} (plan {expected.name!r} from {expected.source}): its sha256 is "
                f"{digest}, the record says {expected.sha256}; the attachment was altered "
                "after the gateway used it, and the audit does not use it",
                seq,
            )
            continue
        if digest in parsed or digest in failed:
            continue
        seq, record = recorded[digest]
        suffix = name.rsplit(".", 1)[-1].lower()
        try:
            if suffix not in ("toml", "json"):
                raise PlanError(f"unknown file type {suffix!r} (not .toml or .json)")
            plan = plan_from_bytes(data, "toml" if suffix == "toml" else "json", name)
        except PlanError as exc:
            failed[digest] = f"its attachment {name!r} does not parse"
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} matches the /plan record at seq {seq} "
                f"(sha256 {digest}) but does not parse: {exc}",
                seq,
            )
            continue
        described = (plan.name, plan.start_id, len(plan.waypoints), plan.segment_count)
        expected_d = (record.name, record.start, record.waypoints, record.segments)
        if described != expected_d:
            failed[digest] = f"its attachment {name!r} is not the plan the record describes"
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} parses as (name, start, waypoints, "
                f"segments) = {described}, the /plan record at seq {seq} says {expected_d}",
                seq,
            )
            continue
        parsed[digest] = plan

    if not records:
        why = "the log has no /plan record: the plan in force is unknown"
        return [_PlanInForce(-1, None, None, why, "no-plan-record")]
    in_force = [
        _PlanInForce(-1, None, None, "it precedes the log's first /plan record", "no-plan-record")
    ]
    for i, (seq, record) in enumerate(records):
        what = f"the plan of the /plan record at seq {seq} ({record.name!r} from {record.source})"
        content = parsed.get(record.sha256)
        if content is None and record.content is not None:
            content = _plan_from_record(record, seq, findings, first)
            if content is None:
                why = f"{what}: its recorded content is not the plan the record describes"
                in_force.append(_PlanInForce(seq, record, None, why, "plan-unusable"))
                continue
        if content is not None:
            in_force.append(_PlanInForce(seq, record, content))
        elif record.sha256 in failed:
            in_force.append(
                _PlanInForce(seq, record, None, f"{what}: {failed[record.sha256]}", "plan-unusable")
            )
        elif Path(record.source).name in altered:
            in_force.append(
                _PlanInForce(
                    seq, record, None, f"{what}: its attachment was altered", "plan-altered"
                )
            )
        elif i == 0:
            # the gateway attaches the plan it starts with to every file
            why = f"{what}: it is not attached to the log"
            findings.add("plan", first, f"{why} (sha256 {record.sha256})", seq)
            in_force.append(_PlanInForce(seq, record, None, why, "plan-missing"))
        else:
            why = (
                f"{what}: swapped in at run time; the log holds only its sha256 "
                f"{record.sha256}, not its content"
            )
            in_force.append(_PlanInForce(seq, record, None, why, "plan-swapped"))
    return in_force


def _plan_from_record(record: PlanRecord, seq: int, findings: _Findings, first: str) -> Any:
    """The plan a /plan record carries (one swapped in at run time), if its content is
    the plan the record describes (sha256, name, counts); else a "plan" finding, None."""
    import hashlib

    from roverguard.gateway.plan import PlanError, plan_from_bytes

    assert record.content is not None
    data = record.content.encode("utf-8")
    digest = hashlib.sha256(data).hexdigest()
    where = f"the /plan record at seq {seq} ({record.name!r} from {record.source})"
    if digest != record.sha256:
        findings.add(
            "plan", first, f"{where}: its content has sha256 {digest}, it says {record.sha256}", seq
        )
        return None
    try:
        plan = plan_from_bytes(data, "json", record.source)
    except PlanError as exc:
        findings.add("plan", first, f"{where}: its content does not parse: {exc}", seq)
        return None
    described = (plan.name, plan.start_id, len(plan.waypoints), plan.segment_count)
    expected = (record.name, record.start, record.waypoints, record.segments)
    if described != expected:
        findings.add(
            "plan", first, f"{where}: its content parses as {described}, it says {expected}", seq
        )
        return None
    return plan


def _plans_of(in_force: Sequence[_PlanInForce], log_seqs: Sequence[int]) -> list[_PlanInForce]:
    """The plan in force for each decision (by envelope seq)."""
    import bisect

    starts = [p.from_seq for p in in_force]
    return [in_force[max(0, bisect.bisect_left(starts, seq) - 1)] for seq in log_seqs]


def _report_unavailable(
    in_force: Sequence[_PlanInForce],
    plans: Sequence[_PlanInForce],
    decisions: Sequence[_Decision],
    findings: _Findings,
    first: str,
) -> None:
    """One finding per swapped-in plan the audit cannot read, with its decisions."""
    for entry in in_force:
        if entry.cause != "plan-swapped":
            continue
        under = [d.seq for d, p in zip(decisions, plans, strict=True) if p is entry]
        span = f"decisions {under[0]} to {under[-1]}" if under else "no decisions"
        findings.add(
            "plan-unavailable",
            first,
            f"{entry.why}: {len(under)} decision(s) ran under it ({span}); their fallbacks "
            "that need the plan cannot be recomputed (unchecked-command)",
            entry.from_seq,
        )


def _replay_progress(
    decoded: _Decoded,
    decisions: Sequence[_Decision],
    log_seqs: Sequence[int],
    in_force: Sequence[_PlanInForce],
    config: EngineConfig | None = None,
) -> Any:
    """Plan progress replayed over the run's records in log (envelope seq) order."""
    events: list[tuple[int, EventKind, Any]] = [
        (entry.from_seq, "plan", entry.plan) for entry in in_force if entry.from_seq >= 0
    ]
    events.extend(
        (seq, "state", s) for seq, s in zip(decoded.state_log_seqs, decoded.states, strict=True)
    )
    events.extend((seq, "decision", d) for seq, d in zip(log_seqs, decisions, strict=True))
    events.sort(key=lambda event: (event[0], event[1] != "plan"))
    ordered: list[tuple[EventKind, Any]] = [(kind, value) for _, kind, value in events]
    skew_ns = seconds_to_ns(config.max_clock_skew_s) if config is not None else 0
    # As the engine computes it (gateway/engine.py, _k_horizon_ns), to the ns.
    history_ns = (
        round((config.max_state_age_s + config.max_clock_skew_s + config.params.T) * 1e9)
        if config is not None
        else None
    )
    return replay(
        ordered,
        lambda d: d.params.eps,
        accel_of=lambda d: d.params.A,
        skew_ns=skew_ns,
        history_ns=history_ns,
    )


def audit_run(
    files: Sequence[_FileMeta],
    key: bytes | None = None,
    *,
    strict: bool = False,
    plot: Path | None = None,
) -> RunReport:
    """Audit one run (its files in chain order); see the module docstring."""
    findings = _Findings()
    first = str(files[0].path)
    for meta in files:
        if meta.torn:
            findings.add(
                "torn",
                str(meta.path),
                f"{meta.path}: log file is torn (no summary; the writer was killed or crashed); "
                f"run `roverguard recover {meta.path}` and audit the recovered file",
            )
        elif meta.error:
            findings.add("unreadable", str(meta.path), f"{meta.path}: {meta.error}")
    started = time.perf_counter()
    decoded = _decode_files(files)
    decode_s = time.perf_counter() - started
    for file, message in decoded.errors:
        findings.add("unreadable", file, f"{file}: {message}")
    order = sorted(range(len(decoded.decisions)), key=lambda i: decoded.decisions[i].seq)
    decisions = [decoded.decisions[i] for i in order]
    log_seqs = [decoded.decision_log_seqs[i] for i in order]
    chain = _chain_report(files, key, findings)
    gaps = _gap_report(files, decoded, findings)
    config = _run_config(files[0].run_meta, findings, first)
    _check_params(decisions, config, findings, first)
    in_force = _resolve_plans(decoded, findings, first)
    plans = _plans_of(in_force, log_seqs)
    _report_unavailable(in_force, plans, decisions, findings, first)
    progress = _replay_progress(decoded, decisions, log_seqs, in_force, config)
    for departure in progress.departures:
        findings.add("progress", first, departure.message)
    contexts = _contexts(decisions, plans, progress.current, config)
    reverified = _reverify(decisions, contexts, plans, findings, first)
    reverify = msgspec.structs.replace(reverified.report, decode_s=decode_s)
    commands, bad_commands = _check_commands(
        decisions, contexts, plans, config, reverified.projected_ok, findings, first
    )
    timing, fallback_time = _timing(decisions, findings, first)

    states = decoded.states
    used = [s for s in states if s.rejected is None]
    times = [d.decided_mono_ns for d in decisions] + [s.received_mono_ns for s in states]
    stats = _finish_stats(
        Stats(
            decisions=len(decisions),
            accepted=sum(1 for d in decisions if d.outcome == "accepted"),
            ctrl_failures=int(np.count_nonzero(~reverified.ok)),
            plant_checks=sum(1 for s in states if s.plant is not None),
            plant_failures=sum(1 for s in states if s.plant is not None and not s.plant.ok),
            duration_s=(max(times) - min(times)) / 1e9 if times else 0.0,
            fallback_time_s=fallback_time,
            speed_sum=float(sum(s.sample.v for s in used)),
            speed_samples=len(used),
            waypoints_reached=sum(1 for s in states if s.advanced_to is not None),
            clause_failures={k: v for k, v in reverified.clause_failures.items() if v},
        )
    )
    vehicle = decisions[0].vehicle if decisions else (config.vehicle if config else "?")
    failing = set(FAILING_KINDS) | (set(STRICT_KINDS) if strict else set())
    ok = not any(kind in failing for kind in findings.totals)
    plot_name: str | None = None
    if plot is not None:
        from roverguard.gateway.audit_plot import plot_run

        plan = next((p.plan for p in in_force if p.plan is not None), None)
        data = _plot_data(files[0], vehicle, plan, decisions, states, reverified, bad_commands)
        try:
            plot_run(data, plot)
        except (OSError, RuntimeError) as exc:  # checked up front; this is a race or a full disk
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise AuditError(f"{plot}: cannot write the plot: {why}") from None
        plot_name = str(plot)
    files_report = []
    for meta in files:
        count, first_seq, last_seq = decoded.messages_per_file.get(str(meta.path), (0, None, None))
        files_report.append(
            FileReport(
                path=str(meta.path),
                run_id=meta.run_id,
                file_index=meta.file_index,
                torn=meta.torn,
                recover_command=f"roverguard recover {meta.path}" if meta.torn else None,
                messages=count,
                first_seq=first_seq,
                last_seq=last_seq,
            )
        )
    return RunReport(
        run_id=files[0].run_id,
        vehicle=vehicle,
        files=files_report,
        chain=chain,
        gaps=gaps,
        reverify=reverify,
        commands=commands,
        timing=timing,
        stats=stats,
        progress_departures=len(progress.departures),
        findings=findings.items,
        findings_total=findings.totals,
        plot=plot_name,
        ok=ok,
    )


def _plot_data(
    meta: _FileMeta,
    vehicle: str,
    plan: Any,
    decisions: Sequence[_Decision],
    states: Sequence[_State],
    reverified: _Reverified,
    bad_commands: set[int],
) -> PlotData:
    from roverguard.gateway.plan import segment_bands

    eps = decisions[0].params.eps if decisions else 1.0
    bands = segment_bands(plan, eps) if plan is not None else ()
    t0 = min([d.decided_mono_ns for d in decisions] + [s.received_mono_ns for s in states] or [0])
    used = [s for s in states if s.rejected is None]
    with_state = [(i, d) for i, d in enumerate(decisions) if d.state is not None]
    classes = [
        2
        if (i in reverified.unsound or i in bad_commands)
        else (0 if d.outcome == "accepted" else 1)
        for i, d in with_state
    ]
    failed_rows = [reverified.monitored[int(j)] for j in np.flatnonzero(~reverified.ok)]

    def arr(values: Sequence[float]) -> FloatArray:
        return np.asarray(values, dtype=np.float64)

    return PlotData(
        title=f"{vehicle} run {meta.run_id[:12]} ({meta.path.name})",
        bands=tuple(bands),
        state_t=arr([(s.received_mono_ns - t0) / 1e9 for s in used]),
        state_east=arr([s.sample.east for s in used]),
        state_north=arr([s.sample.north for s in used]),
        state_v=arr([s.sample.v for s in used]),
        state_vl=arr([s.relative.vl if s.relative else math.nan for s in used]),
        state_vh=arr([s.relative.vh if s.relative else math.nan for s in used]),
        plant_failed_t=arr(
            [
                (s.received_mono_ns - t0) / 1e9
                for s in states
                if s.plant is not None and not s.plant.ok
            ]
        ),
        decision_t=arr([(d.decided_mono_ns - t0) / 1e9 for _, d in with_state]),
        decision_east=arr([d.state.east for _, d in with_state if d.state is not None]),
        decision_north=arr([d.state.north for _, d in with_state if d.state is not None]),
        decision_class=np.asarray(classes, dtype=np.int8),
        ctrl_failed_t=arr([(decisions[i].decided_mono_ns - t0) / 1e9 for i in failed_rows]),
    )


# =========================================================================== fleets, CLI


def _audit_group(
    args: tuple[list[_FileMeta], bytes | None, bool, Path | None],
) -> RunReport:
    files, key, strict, plot = args
    return audit_run(files, key, strict=strict, plot=plot)


def _summary(vehicle: str, runs: Sequence[RunReport]) -> Summary:
    stats = Stats()
    totals: dict[str, int] = {}
    for run in runs:
        stats = _add_stats(stats, run.stats)
        for kind, count in run.findings_total.items():
            totals[kind] = totals.get(kind, 0) + count
    return Summary(
        vehicle=vehicle,
        runs=len(runs),
        stats=stats,
        findings_total=totals,
        ok=all(r.ok for r in runs),
    )


def check_plot_target(path: Path) -> None:
    """Raise :class:`AuditError` unless a picture can be written at ``path``: matplotlib
    is installed, the directory exists, the path is not a directory and can be opened for
    writing (checked by opening it; a file that did not exist is removed again)."""
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise AuditError(f"--plot {path}: needs matplotlib: pip install 'roverguard[plot]'")
    if path.is_dir():
        raise AuditError(f"--plot {path}: is a directory, not a file")
    if not path.parent.is_dir():
        raise AuditError(f"--plot {path}: directory {path.parent} does not exist")
    existed = path.exists()
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        raise AuditError(f"--plot {path}: cannot write: {exc.strerror or exc}") from None
    if not existed:
        path.unlink(missing_ok=True)


def audit(
    paths: Sequence[Path | str],
    *,
    key: bytes | None = None,
    strict: bool = False,
    plot: Path | None = None,
    workers: int = 2,
) -> AuditReport:
    """Audit files, directories or globs of logs; runs in parallel processes when
    there are several. With ``plot``, one picture per run (``out.png``, or
    ``out-<run>.png`` when there are several runs), every target checked writable before
    the audit runs (:func:`check_plot_target`)."""
    groups = group_runs(expand_paths(paths))
    jobs: list[tuple[list[_FileMeta], bytes | None, bool, Path | None]] = []
    for files in groups:
        target: Path | None = None
        if plot is not None:
            target = plot
            if len(groups) > 1:
                target = plot.with_name(f"{plot.stem}-{files[0].run_id[:12]}{plot.suffix}")
        if target is not None:
            check_plot_target(target)
        jobs.append((files, key, strict, target))
    if len(jobs) > 1 and workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            runs = list(pool.map(_audit_group, jobs))
    else:
        runs = [_audit_group(job) for job in jobs]
    by_vehicle: dict[str, list[RunReport]] = {}
    for run in runs:
        by_vehicle.setdefault(run.vehicle, []).append(run)
    vehicles = [_summary(vehicle, rs) for vehicle, rs in sorted(by_vehicle.items())]
    total = _summary("*", runs)
    return AuditReport(
        strict=strict, runs=runs, vehicles=vehicles, total=total, exit_code=0 if total.ok else 1
    )


def audit_command(
    paths: Sequence[Path | str],
    json_out: bool,
    strict: bool,
    plot: Path | None,
    key: bytes | None,
    workers: int = 2,
) -> int:
    """``roverguard audit FILE_OR_DIR... [--json] [--strict] [--plot out.png]
    [--key-file K]``: print the report (rich, or JSON) and return the exit code:
    0 clean; 1 on an unsound accept, a command that is neither setpoint nor fallback, a
    fallback sent that cannot be recomputed (unchecked-command), a plan attachment that
    does not match its /plan record or does not parse, a broken or unverifiable chain, a
    gap, a missing or torn file (and with ``--strict`` any breach of T); 2 if the audit
    cannot start (no such file, a --plot path that cannot be written)."""
    import sys

    try:
        report = audit(paths, key=key, strict=strict, plot=plot, workers=workers)
    except AuditError as exc:
        print(f"roverguard audit: {exc}", file=sys.stderr)
        return 2
    if json_out:
        sys.stdout.write(msgspec.json.encode(report).decode() + "\n")
    else:
        print_report(report)
    return report.exit_code


_CLOSED_TEXT: dict[bool | None, str] = {
    True: ", closed",
    False: ", not closed (the gateway crashed or was killed, or the log was cut at either end)",
    None: "",
}


def print_report(report: AuditReport) -> None:
    """The human report (rich): one block per run, then per vehicle and the total."""
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False)
    for run in report.runs:
        mark = "[green]PASS[/]" if run.ok else "[bold red]FAIL[/]"
        console.rule(f"{mark} {run.vehicle} run {run.run_id} ({len(run.files)} file(s))")
        c, g, r, m, t = run.chain, run.gaps, run.reverify, run.commands, run.timing
        console.print(
            f"chain: {c.status}{' (keyed)' if c.keyed else ''}"
            + _CLOSED_TEXT[c.closed]
            + (
                f" - first break at seq {c.break_seq} in {c.break_file}: {c.reason}"
                if c.status == "broken"
                else ""
            )
            + (f" - {c.reason}" if c.status == "unverified" else "")
        )
        console.print(
            f"gaps: {g.missing} seqs missing in {len(g.holes)} hole(s), {g.gap_records} gap record(s)"
        )
        console.print(
            f"re-verified {r.checked} decisions ({r.boxes} boxes, {r.points} points; "
            f"{r.exact_rows} exact, {r.box_rows_rechecked} box re-checks): "
            f"[{'red' if r.unsound_accepts else 'green'}]{r.unsound_accepts} unsound accepts[/], "
            f"{r.rejected_but_admissible} rejected-but-admissible; decode {r.decode_s:.3f} s, "
            f"verify {r.verify_s:.3f} s"
        )
        console.print(
            f"commands: {m.accepted_checked} accepted, {m.fallback_checked} fallbacks checked, "
            f"[{'red' if m.mismatches else 'green'}]{m.mismatches} mismatches[/], "
            f"[{'red' if m.unchecked else 'green'}]{m.unchecked} unchecked[/]"
            + (
                " ("
                + ", ".join(f"{n} {cause}" for cause, n in sorted(m.unchecked_by_cause.items()))
                + ")"
                if m.unchecked_by_cause
                else ""
            )
        )
        console.print(
            f"timing: T = {t.T_s} s, max interval {t.max_interval_s:.4f} s, {t.T_breaches} breaches of T, "
            f"{t.watchdog_fallbacks} watchdog fallbacks, clocks: {t.mono_backwards} mono / "
            f"{t.wall_backwards} wall backwards, {t.clock_disagreements} disagreements"
        )
        for finding in run.findings:
            failing = finding.kind in FAILING_KINDS or (
                report.strict and finding.kind in STRICT_KINDS
            )
            style = "red" if failing else "yellow"
            console.print(f"  [{style}]{finding.kind}[/] {finding.message}")
        more = sum(run.findings_total.values()) - len(run.findings)
        if more > 0:
            console.print(f"  ... and {more} more findings ({run.findings_total})")
        if run.plot:
            console.print(f"plot: {run.plot}")
    table = Table(title="Table II: per vehicle and total")
    for column in (
        "vehicle",
        "runs",
        "decisions",
        "accepted %",
        "ctrl fail %",
        "plant fail %",
        "fallback time s",
        "avg speed m/s",
        "waypoints",
        "result",
    ):
        table.add_column(column)
    for summary in [*report.vehicles, report.total]:
        s = summary.stats
        table.add_row(
            "total" if summary.vehicle == "*" else summary.vehicle,
            str(summary.runs),
            str(s.decisions),
            f"{s.accepted_pct:.1f}",
            f"{s.ctrl_failures_pct:.2f}",
            f"{s.plant_failures_pct:.2f}",
            f"{s.fallback_time_s:.2f}",
            f"{s.average_speed:.2f}",
            str(s.waypoints_reached),
            "PASS" if summary.ok else "FAIL",
        )
    console.print(table)
    clauses = report.total.stats.clause_failures
    if clauses:
        console.print(
            "failures per clause: " + ", ".join(f"{k} {v}" for k, v in sorted(clauses.items()))
        )


def summary_lines(
    paths: Sequence[Path | str], key: bytes | None = None, *, workers: int = 2
) -> list[str]:
    """A few lines of audit verdict for other commands (``roverguard demo``, ``fleet
    demo``): per vehicle Table II figures and PASS/FAIL, then the total with its failing
    findings; the runs audited in ``workers`` processes."""
    if not paths:
        return ["audit: no logs"]
    try:
        report = audit(paths, key=key, workers=workers)
    except AuditError as exc:
        return [f"audit: {exc}"]
    return _summary_texts(report)


def _summary_texts(report: AuditReport) -> list[str]:
    lines = []
    for summary in [*report.vehicles, report.total]:
        s = summary.stats
        name = "total" if summary.vehicle == "*" else summary.vehicle
        failing = {k: v for k, v in summary.findings_total.items() if k in FAILING_KINDS}
        lines.append(
            f"audit {name}: {'PASS' if summary.ok else 'FAIL'} - {s.decisions} decisions, "
            f"accepted {s.accepted_pct:.1f}%, ctrl fail {s.ctrl_failures_pct:.2f}%, plant fail "
            f"{s.plant_failures_pct:.2f}%, fallback {s.fallback_time_s:.1f} s, avg speed "
            f"{s.average_speed:.2f} m/s, {s.waypoints_reached} waypoints"
            + (f"; {failing}" if failing else "")
        )
    return lines


def summary_report(
    paths: Sequence[Path | str], strict: bool, key: bytes | None, workers: int
) -> int:
    """``roverguard audit --summary``: one line per vehicle (the vehicle named by each
    log's metadata) and the total, for a fleet's directory of logs; the exit code of
    :func:`audit_command`."""
    import sys

    try:
        report = audit(paths, key=key, strict=strict, workers=workers)
    except AuditError as exc:
        print(f"roverguard audit: {exc}", file=sys.stderr)
        return 2
    for line in _summary_texts(report):
        print(line)
    return report.exit_code

"""The audit's reading of logs: files and their metadata, runs grouped by run id, the
records decoded into the audit's own minimal structs (not the gateway's).
"""

from __future__ import annotations

import glob as _glob
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Generic, TypeVar

import msgspec
import numpy as np
import numpy.typing as npt
from roverguard.schemas.audit import (
    Finding,
    FindingKind,
)
from roverguard.schemas.log import (
    GAP_TOPIC,
    META_CHAIN,
    META_FILE_INDEX,
    META_LOG,
    META_RUN,
    META_RUN_ID,
    GapRecord,
    record_kind,
)
from roverguard.schemas.records import (
    ExecutionLimitsRecord,
    MonoNs,
    PlanRecord,
    RelativeBox,
    WallNs,
)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


# =========================================================================== reading logs

R = TypeVar("R")

DECISION_TOPIC = "/decision"  # roverguard.gateway.runtime.DECISION_TOPIC
STATE_TOPIC = "/state"  # roverguard.gateway.runtime.STATE_TOPIC
PLAN_TOPIC = "/plan"
EXECUTION_LIMITS_TOPIC = "/execution_limits"  # roverguard.gateway.runtime's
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
# Each field means what it means in schemas/records.py and schemas/messages.py; the
# aliases and descriptions say which clock each time is on. Enumerations are read as
# str, not Literal: a log with a newer value still decodes, and the audit judges it.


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
    stamp_ns: WallNs
    waypoint: str
    k: float
    a: float


class _Sample(msgspec.Struct, frozen=True):
    stamp_ns: WallNs
    east: float
    north: float
    psi: Annotated[float, msgspec.Meta(description="heading, rad, counter-clockwise from east")]
    v: float
    # Half-widths of the sensing error (0: exact), and of the stamp's.
    pos_err: float = 0.0
    v_err: float = 0.0
    stamp_err_ns: Annotated[int, msgspec.Meta(description="beyond max_clock_skew_s")] = 0


class _Command(msgspec.Struct, frozen=True):
    source: Annotated[str, msgspec.Meta(description="a CommandSource: accepted, fallback")]
    reason: str
    waypoint: str
    k: Annotated[float, msgspec.Meta(description="curvature, 1/m")]
    a: Annotated[float, msgspec.Meta(description="acceleration, m/s^2")]
    v_target: float = 0.0
    decided_ns: MonoNs | None = None
    valid_until_ns: MonoNs | None = None
    valid_until_wall_ns: WallNs | None = None
    v_basis: Annotated[
        float | None, msgspec.Meta(description="None: a log from before the execution contract")
    ] = None


class _Verdict(msgspec.Struct, frozen=True):
    ok: bool
    failed: tuple[str, ...] = ()


class _Decision(msgspec.Struct, frozen=True):
    seq: int
    vehicle: str
    kind: Annotated[str, msgspec.Meta(description="a DecisionKind: setpoint, watchdog, ...")]
    decided_mono_ns: MonoNs
    decided_wall_ns: WallNs
    current_waypoint: str
    params: _Params
    outcome: Annotated[str, msgspec.Meta(description="an Outcome: accepted, rejected")]
    setpoint: _Setpoint | None = None
    state: _Sample | None = None
    state_received_mono_ns: MonoNs | None = None
    relative: RelativeBox | None = None
    relative_parts: tuple[RelativeBox, ...] = ()
    verdict: _Verdict | None = None
    reasons: tuple[str, ...] = ()
    command: _Command | None = None


class _State(msgspec.Struct, frozen=True):
    seq: int
    received_mono_ns: MonoNs
    sample: _Sample
    received_wall_ns: WallNs = 0
    relative: RelativeBox | None = None
    plant: _Verdict | None = None
    rejected: str | None = None
    advanced_to: str | None = None


_DECODE_DECISION = msgspec.json.Decoder(_Env[_Decision])
_DECODE_STATE = msgspec.json.Decoder(_Env[_State])
_DECODE_GAP = msgspec.json.Decoder(_Env[GapRecord])
_DECODE_PLAN = msgspec.json.Decoder(_Env[PlanRecord])
_DECODE_LIMITS = msgspec.json.Decoder(_Env[ExecutionLimitsRecord])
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
    from roverguard.decisionlog.chain import DecisionLogError
    from roverguard.decisionlog.reading import is_torn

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
    from roverguard.decisionlog.reading import log_files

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
    # (envelope seq, record) of each /execution_limits record (audit/execution.py)
    execution_limits: list[tuple[int, ExecutionLimitsRecord]] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)  # (file, name, data)
    errors: list[tuple[str, str]] = field(default_factory=list)  # (file, message)
    messages_per_file: dict[str, tuple[int, int | None, int | None]] = field(default_factory=dict)


def _decode_files(files: Sequence[_FileMeta]) -> _Decoded:
    """One linear pass over every whole file: decisions, states, gaps, plans, seqs."""
    from mcap.records import Attachment, Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader
    from roverguard.decisionlog.reading import is_derived

    out = _Decoded()
    for meta in files:
        if meta.torn or meta.error:
            continue
        channels: dict[int, str] = {}
        derived: set[int] = set()
        count, first, last = 0, None, None
        try:
            with open(meta.path, "rb") as f:
                for record in StreamReader(f, validate_crcs=False).records:
                    if isinstance(record, Message):
                        if record.channel_id in derived:
                            continue  # the Foxglove scene: a view, not a record
                        # ``/<vehicle>/decision`` and the old ``/decision`` alike
                        topic = record_kind(channels.get(record.channel_id, ""))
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
                            elif topic == EXECUTION_LIMITS_TOPIC:
                                env_x = _DECODE_LIMITS.decode(data)
                                out.execution_limits.append((env_x.seq, env_x.record))
                                seq = env_x.seq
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
                        if is_derived(record):
                            derived.add(record.id)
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

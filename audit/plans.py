"""The plans in force over a run (its attachments and plan records) and the replay of
plan progress from the logged states (docs/model.md "Plans").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roverguard.audit.box import (
    seconds_to_ns,
)
from roverguard.audit.progress import EventKind, replay
from roverguard.audit.reading import _Decision, _Decoded, _Findings
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.records import PlanRecord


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

"""The audit report of ``roverguard audit`` (``--json``): one Struct per part, with its
JSON Schema (:func:`audit_json_schema`).

What each part answers (docs/model.md section in brackets):
  * ``FileReport``, ``ChainReport``, ``GapReport``: is the log whole, untampered and
    complete (the decision log's hash chain and gap records, ``roverguard.schemas.log``);
  * ``ReverifyReport``: does every recorded verdict agree with the controller monitor
    recomputed from the recorded inputs ["Controller monitor", "Arithmetic"];
  * ``CommandReport``: was every command sent the accepted setpoint or the fallback the
    model defines for that state, recomputed with the plan in force, whose attachment must
    match the log's /plan record (sha256) ["Fallback"];
  * ``TimingReport``: did a decision follow at least every T, and did the clocks behave
    ["Plant", t <= T];
  * ``Stats``: the shape of the paper's Table II ["Reference settings"].

Units: times in seconds (``_s``), speeds in m/s, shares in percent (``_pct``).

Schema evolution (old reports must still decode): fields are only added, with defaults;
never renamed, retyped or removed; ``REPORT_FORMAT`` changes only if a meaning changes.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec

REPORT_FORMAT = "roverguard-audit/1"

Count = Annotated[int, msgspec.Meta(ge=0)]
Percent = Annotated[float, msgspec.Meta(ge=0.0, le=100.0)]
SeqRange = tuple[int, int]

FindingKind = Literal[
    "torn",  # the file has no summary (crash); recover it first
    "unreadable",  # not an MCAP decision log, or a record that does not decode
    "chain",  # the hash chain is broken, or could not be checked
    "gap",  # sequence numbers missing (declared by gap records or not)
    "missing-file",  # a rotated file of the run is absent
    "unsound-accept",  # recorded accepted, the monitor rejects: the headline failure
    "verdict-mismatch",  # recorded rejected by the monitor, but the monitor accepts
    "command-mismatch",  # the command sent is neither the setpoint nor the fallback
    "input-mismatch",  # an accept's waypoint or relative box is not the recorded state's
    "unchecked-command",  # a fallback went out that cannot be recomputed (no usable plan)
    "T-breach",  # more than T between two decisions
    "clock",  # a clock went backwards, or wall and monotonic time disagree
    "plan",  # a plan attachment differs from its /plan record (sha256), or does not parse
    "plan-unavailable",  # a plan swapped in at run time is not in the log (only its hash)
    "undecided",  # the audit's sound evaluator could not decide an accepted command
    "progress",  # plan progress departs from the replay of the logged states
    "config",  # a record's params are not the (chained) config's, or the config is unusable
    "metadata-unchained",  # the log has no start record: its metadata is not chained
    "contract",  # the log predates the execution contract (commands without v_basis)
]

FAILING_KINDS: frozenset[str] = frozenset(
    {
        "torn",
        "unreadable",
        "chain",
        "gap",
        "missing-file",
        "unsound-accept",
        "command-mismatch",
        "input-mismatch",
        "unchecked-command",
        "plan",
        "undecided",
        "progress",
        "config",
    }
)
"""Findings that make ``roverguard audit`` exit non-zero. ``unchecked-command`` is
among them: the command was sent to the actuators, and nothing checked it.
``plan-unavailable`` is not: it only explains the unchecked commands it causes (a run
whose fallbacks all had a monitored setpoint needs no plan)."""
STRICT_KINDS: frozenset[str] = frozenset({"T-breach", "metadata-unchained"})
"""Findings that also make it exit non-zero with ``--strict``."""


class Finding(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """One problem found, where it is, and what it means."""

    kind: FindingKind
    file: str
    seq: int | None = None
    message: str


class FileReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """One MCAP file of a run."""

    path: str
    run_id: str
    file_index: int
    torn: bool = False
    recover_command: str | None = None  # the command that makes a torn file readable
    messages: Count = 0
    first_seq: int | None = None
    last_seq: int | None = None


class ChainReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The hash chain across the run's files; ``following_*`` describe what comes after
    the first broken link: how many records, how many of them still chain onto their
    stored predecessor (a single altered record leaves the rest consistent), and the
    seqs of further breaks (the first few)."""

    status: Literal["intact", "broken", "unverified"]
    keyed: bool  # the log declares a keyed chain
    key_given: bool
    break_seq: int | None = None
    break_topic: str | None = None
    break_file: str | None = None
    break_position: int | None = None
    reason: str | None = None
    following_records: Count = 0
    following_consistent: Count = 0
    following_breaks: list[int] = msgspec.field(default_factory=list)
    closed: bool | None = None
    """The run's end record is its last record and the run is whole (it closed); False:
    the gateway crashed or was killed, or the log was cut at either end (the chain cannot
    tell which); None: the chain was not verified."""
    metadata_chained: bool | None = None
    """The run's start record holds the hashes of its metadata (the config) and
    attachments (the plan), and every file matches them; False: a log from before start
    records (its config and plan are unverified); None: the chain was not verified."""


class GapReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Holes in the run's sequence numbers, and the gap records that declare them."""

    holes: list[SeqRange] = msgspec.field(default_factory=list)
    declared: list[SeqRange] = msgspec.field(default_factory=list)
    undeclared: list[SeqRange] = msgspec.field(default_factory=list)
    gap_records: Count = 0
    missing: Count = 0


class ReverifyReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Every monitored decision recomputed: points with the vectorised interval filter
    and the exact evaluator for undecided rows; boxes (dxy or dv > 0) as boxes, with the
    engine's own box evaluator for undecided rows (unknown counts as failed)."""

    checked: Count = 0
    points: Count = 0
    boxes: Count = 0
    exact_rows: Count = 0  # point rows the interval filter left to the exact evaluator
    box_rows_rechecked: Count = 0  # box rows left to the scalar box evaluator
    unsound_accepts: Count = 0
    unverifiable_accepts: Count = 0  # accepted without recorded inputs: counted unsound
    rejected_but_admissible: Count = 0
    decode_s: float = 0.0
    verify_s: float = 0.0
    undecided: Count = 0  # accepted commands the sound evaluator could not decide
    rebuilt: Count = 0  # rows checked on the box the audit rebuilt from the logged inputs
    narrow_boxes: Count = 0  # logged boxes narrower than the logged inputs imply
    monitor_sha256: str = ""  # of the ModelPlex controller monitor the audit evaluates


class CommandReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Every command checked against the accepted setpoint or the defined fallback."""

    accepted_checked: Count = 0
    fallback_checked: Count = 0
    mismatches: Count = 0
    unchecked: Count = 0  # fallbacks sent that could not be recomputed: they fail the audit
    by_reason: dict[str, int] = msgspec.field(default_factory=dict)
    # fields found wrong, by field name (k, a, v_basis, v_target, valid_until, waypoint...)
    by_field: dict[str, int] = msgspec.field(default_factory=dict)
    # why they could not be: "no-plan-record", "plan-missing" (not attached),
    # "plan-altered" (sha256 differs), "plan-unusable" (does not parse or is not the plan
    # recorded), "plan-swapped" (swapped in at run time, content not logged),
    # "unknown-waypoint" (not in the plan in force)
    unchecked_by_cause: dict[str, int] = msgspec.field(default_factory=dict)


class TimingReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Intervals between decisions (monotonic), ages, watchdog and clock behaviour."""

    T_s: Annotated[float | None, msgspec.Meta(description="the model's T (last decision)")] = None
    max_interval_s: float = 0.0
    T_breaches: Annotated[Count, msgspec.Meta(description="intervals longer than T")] = 0
    max_setpoint_age_s: Annotated[
        float | None, msgspec.Meta(description="decision wall time less the setpoint's stamp")
    ] = None
    max_state_age_s: Annotated[float | None, msgspec.Meta(description="since its receipt")] = None
    watchdog_fallbacks: Count = 0
    # Intervals in which either clock went backwards, or the two clocks disagreed by more
    # than 0.05 s (audit/reading.py CLOCK_DISAGREEMENT_S), and the largest disagreement.
    mono_backwards: Count = 0
    wall_backwards: Count = 0
    clock_disagreements: Count = 0
    max_clock_disagreement_s: float = 0.0


class Stats(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Table II of the paper: counts (summable across runs) and the shares built from
    them. ``ctrl_failures``: decisions whose recomputed controller monitor failed;
    ``plant_failures``: state samples whose recorded plant monitor failed."""

    decisions: Count = 0
    accepted: Count = 0
    ctrl_failures: Count = 0
    plant_checks: Annotated[Count, msgspec.Meta(description="states with a plant verdict")] = 0
    plant_failures: Count = 0
    duration_s: Annotated[float, msgspec.Meta(description="first to last record, monotonic")] = 0.0
    fallback_time_s: Annotated[
        float, msgspec.Meta(description="under fallbacks: each until the next decision or T")
    ] = 0.0
    # Of the states used (not screened out): their speeds summed, and how many.
    speed_sum: float = 0.0
    speed_samples: Count = 0
    waypoints_reached: Annotated[
        Count, msgspec.Meta(description="states that advanced the plan")
    ] = 0
    clause_failures: dict[str, int] = msgspec.field(default_factory=dict)
    # Shares: accepted_pct and ctrl_failures_pct of the decisions.
    accepted_pct: Percent = 0.0
    ctrl_failures_pct: Percent = 0.0
    plant_failures_pct: Annotated[Percent, msgspec.Meta(description="of plant_checks")] = 0.0
    fallback_time_pct: Annotated[Percent, msgspec.Meta(description="of duration_s")] = 0.0
    average_speed: Annotated[float, msgspec.Meta(description="speed_sum / speed_samples, m/s")] = (
        0.0
    )


class RunReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """One run (the files sharing a run id, in chain order)."""

    run_id: str
    vehicle: str
    files: list[FileReport]
    chain: ChainReport
    gaps: GapReport
    reverify: ReverifyReport
    commands: CommandReport
    timing: TimingReport
    stats: Stats
    progress_departures: Count = 0  # states where the engine's progress is not the replay's
    findings: list[Finding] = msgspec.field(default_factory=list)
    findings_total: dict[str, int] = msgspec.field(default_factory=dict)
    plot: str | None = None
    ok: bool = True  # no failing finding (strict findings included under --strict)


class Summary(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Runs of one vehicle (or of the whole fleet, ``vehicle == "*"``) added up."""

    vehicle: str
    runs: Count
    stats: Stats
    findings_total: dict[str, int] = msgspec.field(default_factory=dict)
    ok: bool = True


class AuditReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The whole audit: per run, per vehicle, in total, and the exit code."""

    format: Literal["roverguard-audit/1"] = "roverguard-audit/1"
    strict: bool = False
    runs: list[RunReport] = msgspec.field(default_factory=list)
    vehicles: list[Summary] = msgspec.field(default_factory=list)
    total: Summary
    exit_code: int = 0


def audit_json_schema() -> dict[str, Any]:
    """The JSON Schema of :class:`AuditReport` (``msgspec.json.schema``)."""
    schema: dict[str, Any] = msgspec.json.schema(AuditReport)
    return schema

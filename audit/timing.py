"""The audit's timing findings: decision gaps against T, ages, check-to-send times."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from roverguard.audit.reading import CLOCK_DISAGREEMENT_S, _Decision, _Findings
from roverguard.schemas.audit import (
    TimingReport,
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
    # Either clock stepping back between two decisions (the wall clock: by how much).
    for clock, steps, by_how_much in (("monotonic", dm, False), ("wall", dw, True)):
        for j in map(int, np.flatnonzero(steps < 0)):
            amount = f" by {-steps[j] / 1e9:.4f} s" if by_how_much else ""
            seq = decisions[j + 1].seq
            findings.add(
                "clock", file, f"{clock} clock went backwards{amount} before decision {seq}", seq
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

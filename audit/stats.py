"""The audit's statistics per run and per vehicle."""

from __future__ import annotations

import msgspec
from roverguard.schemas.audit import (
    Stats,
)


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

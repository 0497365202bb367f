"""Rule 7a re-checked: every accepted command against the vehicle's execution limits in
force at its decision (docs/autopilots.md; the engine's check is
gateway/execution_limits.py ``execution_violation``, re-derived here in exact rational
arithmetic from the logged inputs, not imported: the audit does not trust the code it
audits).

The limits in force at a decision are those of the latest ``ExecutionLimitsRecord``
before it in the log (the gateway writes one, under the lock its decisions are made
under, whenever the vehicle's reported limits change), else the chained config's
``engine.execution_limits``. For an accepted command (k, a) on its relative box, at the
cycle's top speed v = v + dv + max(a, 0) T, with 0 meaning "no such limit":

1. turn rate:      |k| v <= turn_rate_max
2. lateral:        |k| v <= max(lateral_accel_max / max(v, speed floor), rate floor)
3. slew at switch: |k - k_prev| v <= turn_accel_max T
4. slew in cycle:  |k| |a| <= turn_accel_max
5. speed ramp:     a <= accel_max, -a <= decel_max

k_prev is the curvature of the command in force when it was decided (the latest earlier
decision that sent one); once that one has expired by the actuation bound, the vehicle
has stopped turning and clause 3 must hold from k_prev = 0 as well. The engine rounds
every quantity up, so each command it accepted passes these exact clauses.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from fractions import Fraction

from roverguard.audit.reading import _Decision, _Findings
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.records import ExecutionLimitsRecord


def _limits_in_force(
    records: Sequence[tuple[int, ExecutionLimitsRecord]],
    log_seqs: Sequence[int],
    configured: ExecutionLimits | None,
) -> list[ExecutionLimits | None]:
    """For each decision (its envelope seq), the limits in force when it was made."""
    ordered = sorted(records, key=lambda item: item[0])
    seqs = [seq for seq, _ in ordered]
    out: list[ExecutionLimits | None] = []
    for log_seq in log_seqs:
        index = bisect.bisect_left(seqs, log_seq) - 1
        out.append(configured if index < 0 else ordered[index][1].in_force)
    return out


def _exact(x: float) -> Fraction:
    return Fraction(x)


def execution_clause_failed(
    limits: ExecutionLimits, k: float, a: float, v_high: Fraction, k_prev: float, T: float
) -> str | None:
    """The first clause (module docstring) (k, a) fails on a box whose highest speed is
    ``v_high`` after ``k_prev``, or None; exact arithmetic."""
    fk, fa, fT = _exact(k), _exact(a), _exact(T)
    v = v_high + max(fa, Fraction(0)) * fT
    rate = abs(fk) * v
    if limits.turn_rate_max_rad_s > 0 and rate > _exact(limits.turn_rate_max_rad_s):
        return f"turn rate |k| v = {float(rate):.6g} > {limits.turn_rate_max_rad_s:.6g} rad/s"
    if limits.lateral_accel_max_mps2 > 0:
        divisor = max(v, _exact(limits.lateral_speed_floor_mps))
        floor = _exact(limits.turn_rate_floor_rad_s)
        if divisor > 0:
            allowed = max(_exact(limits.lateral_accel_max_mps2) / divisor, floor)
            if rate > allowed:
                return f"lateral |k| v = {float(rate):.6g} > {float(allowed):.6g} rad/s"
    slew = _exact(limits.turn_accel_max_rad_s2)
    if slew > 0:
        step = abs(fk - _exact(k_prev)) * v
        if step > slew * fT:
            return (
                f"slew |k - k_prev| v = {float(step):.6g} > {float(slew * fT):.6g} rad/s"
                f" (k_prev = {k_prev:.6g})"
            )
        if abs(fk) * abs(fa) > slew:
            return f"slew |k a| = {float(abs(fk) * abs(fa)):.6g} > {float(slew):.6g} rad/s^2"
    if limits.accel_max_mps2 > 0 and fa > _exact(limits.accel_max_mps2):
        return f"accel a = {a:.6g} > {limits.accel_max_mps2:.6g} m/s^2"
    if limits.decel_max_mps2 > 0 and -fa > _exact(limits.decel_max_mps2):
        return f"decel a = {a:.6g} < -{limits.decel_max_mps2:.6g} m/s^2"
    return None


def _check_execution(
    decisions: Sequence[_Decision],
    log_seqs: Sequence[int],
    records: Sequence[tuple[int, ExecutionLimitsRecord]],
    config: EngineConfig | None,
    findings: _Findings,
    file: str,
) -> int:
    """Each accepted command against the limits in force at its decision (module
    docstring); a failure is an "unsound-accept" (the vehicle would not drive what was
    checked). Returns how many accepted commands were checked against some limits."""
    configured = config.execution_limits if config is not None else None
    in_force = _limits_in_force(records, log_seqs, configured)
    actuation_ns = round(config.actuation_bound_s * 1e9) if config is not None else 0
    checked = 0
    previous: _Decision | None = None  # the latest decision that sent a command
    for decision, limits in zip(decisions, in_force, strict=True):
        command = decision.command
        accepted = (
            decision.outcome == "accepted"
            and command is not None
            and command.source == "accepted"
            and decision.relative is not None
        )
        if accepted and limits is not None:
            assert command is not None and decision.relative is not None
            relative = decision.relative
            v_high = _exact(relative.v) + _exact(relative.dv)
            T = decision.params.T
            froms = [0.0]
            if previous is not None and previous.command is not None:
                T_ns = round(T * 1e9)
                live = decision.decided_mono_ns + actuation_ns < previous.decided_mono_ns + T_ns
                froms = [previous.command.k] if live else [previous.command.k, 0.0]
            checked += 1
            for k_prev in froms:
                why = execution_clause_failed(limits, command.k, command.a, v_high, k_prev, T)
                if why is not None:
                    findings.add(
                        "unsound-accept",
                        file,
                        f"decision {decision.seq}: accepted, but the vehicle's execution "
                        f"limits in force reject it (rule 7a): {why}",
                        decision.seq,
                    )
                    break
        if command is not None:
            previous = decision
    return checked

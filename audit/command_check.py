"""Every field an actuator reads, against the accepted setpoint or the model's fallback
(docs/model.md "Fallback", "The command as executed"), and every record's parameters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction

import numpy as np
from roverguard.audit.box import (
    ImpliedBox,
)
from roverguard.audit.commands import (
    capped,
    close,
    fallback_acceleration,
    profile_end,
    steering_curvature,
)
from roverguard.audit.context import _Context
from roverguard.audit.interval import check_rows
from roverguard.audit.kyx import ctrl_monitor
from roverguard.audit.plans import _PlanInForce
from roverguard.audit.reading import _Decision, _Findings, _Params
from roverguard.schemas.audit import (
    CommandReport,
)
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.records import RelativeBox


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
            # The arc through the centre of the audit's box, or of the engine's logged box
            # (a box the reverification holds to contain the audit's: input-mismatch
            # otherwise), for a decision with a setpoint or without (a tick, the shutdown).
            k_stars = {steering_curvature(box.x, box.y)}
            if d.relative is not None:
                k_stars.add(steering_curvature(d.relative.x, d.relative.y))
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

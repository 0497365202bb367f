"""The run's configuration as the audit applies it, and the context of every decision
(its state, the decision in force, the plan).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import msgspec
from roverguard.audit.box import Command as PlantCommand
from roverguard.audit.box import (
    ImpliedBox,
    LoggedInputs,
    curvature_in_force,
    implied_box,
    predicted_part,
    seconds_to_ns,
)
from roverguard.audit.plans import _PlanInForce
from roverguard.audit.reading import _Decision, _Findings
from roverguard.schemas.config import EngineConfig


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
                    inputs = LoggedInputs(
                        waypoint=wp,
                        sample=sample,
                        received_mono_ns=d.state_received_mono_ns,
                        decided_mono_ns=d.decided_mono_ns,
                        decided_wall_ns=d.decided_wall_ns,
                        max_clock_skew_ns=skew_ns,
                        actuation_bound_ns=actuation_ns,
                    )
                    since = inputs.measurement_ns()
                    kappa = curvature_in_force(times, curvatures, since, len(times), d.params.eps)
                    logged = d.relative
                    rebuilt: list[ImpliedBox | None] = []
                    if logged is not None and logged.rule == "predicted" and config is not None:
                        rebuilt = [
                            predicted_part(
                                inputs,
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
                        ctx.box = implied_box(inputs, A=d.params.A, B=d.params.B, kappa=kappa)
        out.append(ctx)
        cmd = d.command
        if cmd is not None:
            times.append(d.decided_mono_ns)
            curvatures.append(abs(cmd.k))
            history.append(PlantCommand(d.decided_mono_ns, cmd.k, cmd.a))
            if d.outcome == "accepted":
                last_k = cmd.k
    return out

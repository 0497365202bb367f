"""Re-verification (docs/model.md "Controller monitor", "Arithmetic"): accepted
commands and projected fallbacks against ModelPlex's monitor on the implied box.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from roverguard.audit.box import (
    ImpliedBox,
    contains,
)
from roverguard.audit.command_check import _limits, _logged_box
from roverguard.audit.context import _Context
from roverguard.audit.interval import RowVerdicts, check_rows
from roverguard.audit.kyx import ctrl_monitor
from roverguard.audit.plans import _PlanInForce
from roverguard.audit.reading import BoolArray, FloatArray, _Decision, _Findings, _Params
from roverguard.schemas.audit import (
    ReverifyReport,
)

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

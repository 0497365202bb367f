"""``roverguard audit``: re-verify a decision log after the fact, independently of the
code that wrote it. See the package docstring for what is checked.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from roverguard.audit.command_check import _check_commands, _check_params
from roverguard.audit.context import _contexts, _run_config
from roverguard.audit.execution import _check_execution
from roverguard.audit.integrity import _chain_report, _gap_report
from roverguard.audit.plans import _plans_of, _replay_progress, _report_unavailable, _resolve_plans
from roverguard.audit.reading import (
    AuditError,
    FloatArray,
    PlotData,
    _Decision,
    _decode_files,
    _FileMeta,
    _Findings,
    _State,
    expand_paths,
    group_runs,
)
from roverguard.audit.report import print_report
from roverguard.audit.reverify import _Reverified, _reverify
from roverguard.audit.stats import _add_stats, _finish_stats
from roverguard.audit.timing import _timing
from roverguard.schemas.audit import (
    FAILING_KINDS,
    STRICT_KINDS,
    AuditReport,
    FileReport,
    RunReport,
    Stats,
    Summary,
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
    _check_execution(decisions, log_seqs, decoded.execution_limits, config, findings, first)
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
        from roverguard.audit.plot import plot_run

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

"""Printing an audit report: tables readable at 80 columns and in pipes."""

from __future__ import annotations

from roverguard.schemas.audit import (
    FAILING_KINDS,
    STRICT_KINDS,
    AuditReport,
)

_CLOSED_TEXT: dict[bool | None, str] = {
    True: ", closed",
    False: ", not closed (the gateway crashed or was killed, or the log was cut at either end)",
    None: "",
}


def print_report(report: AuditReport) -> None:
    """The human report (rich): one block per run, then per vehicle and the total."""
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False)
    for run in report.runs:
        mark = "[green]PASS[/]" if run.ok else "[bold red]FAIL[/]"
        console.rule(f"{mark} {run.vehicle} run {run.run_id} ({len(run.files)} file(s))")
        c, g, r, m, t = run.chain, run.gaps, run.reverify, run.commands, run.timing
        console.print(
            f"chain: {c.status}{' (keyed)' if c.keyed else ''}"
            + _CLOSED_TEXT[c.closed]
            + (
                f" - first break at seq {c.break_seq} in {c.break_file}: {c.reason}"
                if c.status == "broken"
                else ""
            )
            + (f" - {c.reason}" if c.status == "unverified" else "")
        )
        console.print(
            f"gaps: {g.missing} seqs missing in {len(g.holes)} hole(s), {g.gap_records} gap record(s)"
        )
        console.print(
            f"re-verified {r.checked} decisions ({r.boxes} boxes, {r.points} points; "
            f"{r.exact_rows} exact, {r.box_rows_rechecked} box re-checks): "
            f"[{'red' if r.unsound_accepts else 'green'}]{r.unsound_accepts} unsound accepts[/], "
            f"{r.rejected_but_admissible} rejected-but-admissible; decode {r.decode_s:.3f} s, "
            f"verify {r.verify_s:.3f} s"
        )
        console.print(
            f"commands: {m.accepted_checked} accepted, {m.fallback_checked} fallbacks checked, "
            f"[{'red' if m.mismatches else 'green'}]{m.mismatches} mismatches[/], "
            f"[{'red' if m.unchecked else 'green'}]{m.unchecked} unchecked[/]"
            + (
                " ("
                + ", ".join(f"{n} {cause}" for cause, n in sorted(m.unchecked_by_cause.items()))
                + ")"
                if m.unchecked_by_cause
                else ""
            )
        )
        console.print(
            f"timing: T = {t.T_s} s, max interval {t.max_interval_s:.4f} s, {t.T_breaches} breaches of T, "
            f"{t.watchdog_fallbacks} watchdog fallbacks, clocks: {t.mono_backwards} mono / "
            f"{t.wall_backwards} wall backwards, {t.clock_disagreements} disagreements"
        )
        for finding in run.findings:
            failing = finding.kind in FAILING_KINDS or (
                report.strict and finding.kind in STRICT_KINDS
            )
            style = "red" if failing else "yellow"
            console.print(f"  [{style}]{finding.kind}[/] {finding.message}")
        more = sum(run.findings_total.values()) - len(run.findings)
        if more > 0:
            console.print(f"  ... and {more} more findings ({run.findings_total})")
        if run.plot:
            console.print(f"plot: {run.plot}")
    table = Table(title="Table II: per vehicle and total")
    for column in (
        "vehicle",
        "runs",
        "decisions",
        "accepted %",
        "ctrl fail %",
        "plant fail %",
        "fallback time s",
        "avg speed m/s",
        "waypoints",
        "result",
    ):
        table.add_column(column)
    for summary in [*report.vehicles, report.total]:
        s = summary.stats
        table.add_row(
            "total" if summary.vehicle == "*" else summary.vehicle,
            str(summary.runs),
            str(s.decisions),
            f"{s.accepted_pct:.1f}",
            f"{s.ctrl_failures_pct:.2f}",
            f"{s.plant_failures_pct:.2f}",
            f"{s.fallback_time_s:.2f}",
            f"{s.average_speed:.2f}",
            str(s.waypoints_reached),
            "PASS" if summary.ok else "FAIL",
        )
    console.print(table)
    clauses = report.total.stats.clause_failures
    if clauses:
        console.print(
            "failures per clause: " + ", ".join(f"{k} {v}" for k, v in sorted(clauses.items()))
        )

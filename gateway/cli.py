"""The ``roverguard`` command line (typer). Each command's help documents its input."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="roverguard: a formally verified safety gateway for Dubins-type ground robots.",
)


def _show_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"roverguard {version('roverguard')}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_show_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    """roverguard: a formally verified safety gateway for Dubins-type ground robots."""


@app.command()
def check(
    file: Annotated[str, typer.Argument(help="JSON Lines file of checks, or - for stdin")] = "-",
    admissible: Annotated[
        bool,
        typer.Option("--admissible", help="controller replies also carry admissible and projected"),
    ] = False,
) -> None:
    """Check decisions and states against the verified monitor, one JSON line each.

    Controller check: {"kind":"ctrl","params":{"A":3.5,"B":1.5,"T":0.1,"eps":1.0},
    "v":4.0,"waypoint":{"x":12.0,"y":0.5,"vl":2.0,"vh":6.0},"k":0.01,"a":0.5}.
    Plant check: the same with "kind":"plant" and "t" (s since the decision).
    Reply: {"ok":...,"failed":[...],"margins":{...}}; a malformed line gets
    {"ok":false,"error":"line N: ..."}. Exit status 1 if any line was malformed.
    """
    from roverguard.gateway.check import CheckStats, run_check

    stats = CheckStats()
    out = sys.stdout.buffer
    if file == "-":
        source = sys.stdin.buffer
        for reply in run_check(source, admissible=admissible, stats=stats):
            out.write(reply)
            out.flush()
    else:
        path = Path(file)
        try:
            handle = path.open("rb")
        except OSError as error:
            typer.echo(f"roverguard check: cannot open {file}: {error.strerror}", err=True)
            raise typer.Exit(2) from None
        with handle:
            for reply in run_check(handle, admissible=admissible, stats=stats):
                out.write(reply)
        out.flush()
    raise typer.Exit(1 if stats.malformed else 0)


@app.command()
def gateway(
    config: Annotated[
        Path, typer.Option("--config", "-c", help="gateway TOML file (see deploy/gateway.toml)")
    ],
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no live status line")] = False,
    duration: Annotated[
        float | None, typer.Option("--duration", help="stop after this many seconds (tests, demos)")
    ] = None,
) -> None:
    """Run the gateway: check every setpoint, enforce T, send the fallback, log to MCAP.

    The config file holds: plan (the trusted plan file); [engine] vehicle,
    max_setpoint_age_s, max_clock_skew_s, max_state_age_s, watchdog_guard_s,
    fallback_policy (brake|project); [engine.params] A, B, T, eps; [log] directory,
    enabled, stem, rotate_mib, rotate_s, hmac_key_file, queue_limit, process (a log
    process, or a thread); [zenoh] enabled, mode (peer|client), connect, listen, prefix,
    encoding (msgpack|json), multicast_scouting; [mavlink] controller, vehicle (pymavlink
    connection strings), wp_speed and the allowlists; status_interval_s; tick_s;
    gil_switch_interval_ms. SIGINT/SIGTERM: fallback, flush, exit 0.
    """
    from roverguard.gateway.service import run

    raise typer.Exit(run(config, quiet=quiet, duration_s=duration))


@app.command()
def recover(
    file: Annotated[Path, typer.Argument(help="a torn MCAP log (e.g. after kill -9)")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="output file")] = None,
) -> None:
    """Rewrite a torn decision log into a valid one holding every complete record."""
    from roverguard.gateway.decision_log import DecisionLogError
    from roverguard.gateway.decision_log import recover as recover_log

    target = out or file.with_suffix(".recovered.mcap")
    try:
        report = recover_log(file, target)
    except DecisionLogError as error:
        typer.echo(f"roverguard recover: {error}", err=True)
        raise typer.Exit(2) from None
    typer.echo(
        f"recovered {report.records} records (seq {report.first_seq}..{report.last_seq}) "
        f"from {file} into {target}"
    )


@app.command()
def verify(
    paths: Annotated[list[Path], typer.Argument(help="log files or a directory of them")],
    key_file: Annotated[Path | None, typer.Option("--key-file", help="hash-chain key file")] = None,
) -> None:
    """Check a decision log's hash chain: exit 1 at the first broken link."""
    from roverguard.gateway.decision_log import DecisionLogError, verify_chain

    key = key_file.read_bytes().strip() if key_file is not None else None
    try:
        broken = verify_chain(paths if len(paths) > 1 else paths[0], hmac_key=key)
    except DecisionLogError as error:
        typer.echo(f"roverguard verify: {error}", err=True)
        raise typer.Exit(2) from None
    if broken is not None:
        typer.echo(f"broken chain: {broken}")
        raise typer.Exit(1)
    typer.echo("chain intact")


@app.command()
def audit(
    paths: Annotated[list[str], typer.Argument(help="MCAP logs, directories or globs")],
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
    strict: Annotated[bool, typer.Option("--strict", help="also fail on any breach of T")] = False,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="write a PNG of the run(s) here")
    ] = None,
    key_file: Annotated[Path | None, typer.Option("--key-file", help="hash-chain key file")] = None,
) -> None:
    """Re-verify every decision of a log without trusting the gateway that wrote it:
    integrity (MCAP, gaps, hash chain), unsound accepts, fallbacks, T, Table II figures.
    Exit 1 on an unsound accept, a broken chain or a gap (and on T with --strict)."""
    from roverguard.gateway.audit import audit_command
    from roverguard.gateway.service import ConfigError, read_key

    try:
        key = read_key(key_file, "key file") if key_file is not None else None
    except ConfigError as error:
        typer.echo(f"roverguard audit: {error}", err=True)
        raise typer.Exit(2) from None
    raise typer.Exit(audit_command([Path(p) for p in paths], json_out, strict, plot, key))


@app.command()
def demo(
    out: Annotated[
        Path, typer.Option("--out", help="directory for logs, plans and the picture")
    ] = Path("roverguard-demo"),
    budget: Annotated[float, typer.Option("--budget", help="seconds of driving at most")] = 45.0,
    time_scale: Annotated[
        float,
        typer.Option("--time-scale", help="run the worlds this many times faster (model-exact)"),
    ] = 2.0,
    controller: Annotated[
        str, typer.Option("--controller", help="BB, PD1, PD2, PD3, liveness")
    ] = "PD3",
    vehicle: Annotated[str, typer.Option("--vehicle", help="ideal or bicycle")] = "ideal",
    worlds: Annotated[str, typer.Option("--worlds", help="comma-separated: rect,turns,clover")] = (
        "rect,turns,clover"
    ),
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress display")] = False,
) -> None:
    """Gateway + simulated vehicles + PD controllers over Zenoh on 127.0.0.1, all three
    worlds at once; then the audit summary and a PNG of the trajectories. Exit 0 only if
    there was no safety violation."""
    from roverguard.sim.demo import run_demo

    result = run_demo(
        out,
        worlds=tuple(w.strip() for w in worlds.split(",") if w.strip()),
        controller=controller,
        vehicle_kind=vehicle,
        time_scale=time_scale,
        budget_s=budget,
        progress=not quiet,
    )
    typer.echo(result.summary)
    for line in _audit_lines(out / "logs"):
        typer.echo(line)
    if result.picture is not None:
        typer.echo(f"picture: {result.picture}")
    else:
        typer.echo("picture: skipped (install the plot extra: pip install 'roverguard[plot]')")
    raise typer.Exit(1 if result.violations else 0)


def _audit_lines(logs: Path) -> list[str]:
    """The audit's verdict on the demo's logs (empty if the audit is unavailable)."""
    try:
        from roverguard.gateway.audit import summary_lines
    except ImportError:
        return []
    return summary_lines(sorted(logs.glob("*.mcap")))


plan_app = typer.Typer(no_args_is_help=True, help="Plans: validate a plan file.")
app.add_typer(plan_app, name="plan")


@plan_app.command("check")
def plan_check(
    file: Annotated[Path, typer.Argument(help="plan file, TOML or JSON")],
    A: Annotated[float, typer.Option("--A", help="maximum acceleration, m/s^2")] = 3.5,
    B: Annotated[float, typer.Option("--B", help="maximum braking, m/s^2")] = 1.5,
    T: Annotated[float, typer.Option("--T", help="decision period bound, s")] = 0.1,
    eps: Annotated[float, typer.Option("--eps", help="path width and goal radius, m")] = 1.0,
) -> None:
    """Load and validate a plan (errors name the file and field), then report waypoints
    whose speed window is too narrow for A, B, T, segments whose speed limits cannot be
    met in time, and kinks. Exit 1 on any finding, 2 if the file is invalid."""
    from roverguard.gateway.plan import (
        PlanError,
        check_limits,
        load_plan,
        speed_conflicts,
        tangent_breaks,
    )

    try:
        plan = load_plan(file)
    except PlanError as error:
        typer.echo(str(error), err=True)
        raise typer.Exit(2) from None
    narrow = check_limits(plan, A, B, T)
    conflicts = speed_conflicts(plan, A, B, eps)
    kinks = tangent_breaks(plan)
    typer.echo(
        f"plan {plan.name}: {len(plan.waypoints)} waypoints, {plan.segment_count} segments "
        f"(after splitting arcs), start {plan.start_id}"
    )
    for waypoint in narrow:
        typer.echo(f"  speed window too narrow at {waypoint}: needs vh - vl >= max(A, B) T")
    for conflict in conflicts:
        typer.echo(
            f"  {conflict.bound} limit of {conflict.to_id} unreachable from {conflict.from_id or 'rest'}: "
            f"needs {conflict.needed:.1f} m, has {conflict.available:.1f} m"
        )
    for kink in kinks:
        typer.echo(
            f"  kink at {kink.waypoint_id} ({kink.arriving_from} -> {kink.leaving_to}): "
            f"{kink.angle:+.3f} rad"
        )
    findings = len(narrow) + len(conflicts) + len(kinks)
    typer.echo("ok" if not findings else f"{findings} finding(s)")
    raise typer.Exit(1 if findings else 0)


sim_app = typer.Typer(no_args_is_help=True, help="Simulation: the paper's study in-process.")
app.add_typer(sim_app, name="sim")


@sim_app.command("study")
def sim_study(
    worlds: Annotated[str, typer.Option(help="comma-separated worlds")] = "rect,turns,clover",
    controllers: Annotated[
        str, typer.Option(help="comma-separated controllers")
    ] = "BB,PD1,PD2,PD3,liveness",
    seeds: Annotated[str, typer.Option(help="comma-separated seeds")] = "1,2,3",
    vehicle: Annotated[str, typer.Option(help="bicycle or ideal")] = "bicycle",
    csv: Annotated[Path | None, typer.Option(help="write the table as CSV here")] = None,
    markdown: Annotated[Path | None, typer.Option(help="write the table as Markdown here")] = None,
) -> None:
    """Every world x controller x seed, in-process: the paper's Table II, measured."""
    from roverguard.sim.study import study_main

    typer.echo(
        study_main(
            tuple(worlds.split(",")),
            tuple(controllers.split(",")),
            tuple(int(s) for s in seeds.split(",")),
            vehicle,
            processes=2,
            csv_path=csv,
            markdown_path=markdown,
        )
    )


def main() -> None:
    app()


if __name__ == "__main__":
    main()

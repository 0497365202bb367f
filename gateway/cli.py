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


def main() -> None:
    app()


if __name__ == "__main__":
    main()

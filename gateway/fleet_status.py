"""``roverguard fleet status``: every vehicle's live status in one table.

The statuses come from ``<prefix>/*/status`` through the fleet's Zenoh router
(adapters/zenoh_fleet.py ``FleetWatcher``). On a terminal the table updates in place
(rich ``Live``); otherwise one plain line per vehicle per refresh (a log, a pipe);
``--once`` prints the table one time and exits (scripts, tests), ``--json`` prints the
statuses as JSON. A vehicle whose last status is older than ``stale_after_s`` is shown
``STALE``: its gateway stopped publishing, or the network between is gone.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TextIO

import msgspec
from roverguard.adapters.zenoh_fleet import VehicleStatus

if TYPE_CHECKING:
    from rich.table import Table

COLUMNS = (
    ("vehicle", 14, "<"),
    ("state", 8, "<"),
    ("ok", 5, "<"),
    ("dec/s", 6, ">"),
    ("decisions", 9, ">"),
    ("acc %", 6, ">"),
    ("fallbk", 6, ">"),
    ("waypoint", 10, "<"),
    ("seen s", 6, ">"),
)
"""Name, width, alignment: 80 columns with the separating spaces."""


def row_cells(entry: VehicleStatus, now_s: float, stale_after_s: float) -> list[str]:
    """One vehicle's cells, as text (the same for the rich table and the plain lines)."""
    s = entry.status
    age = max(0.0, now_s - entry.received_s)
    stale = age > stale_after_s
    accepted = 100.0 * s.accepted / s.decisions if s.decisions else 0.0
    ok = "STALE" if stale else ("yes" if s.healthy else "NO")
    rate = "-" if entry.rate is None or stale else f"{entry.rate:.1f}"
    waypoint = f"{s.current_waypoint}({s.waypoints_reached})"
    return [
        entry.vehicle,
        s.state,
        ok,
        rate,
        str(s.decisions),
        f"{accepted:.1f}",
        str(s.fallbacks),
        waypoint,
        f"{age:.1f}",
    ]


def plain_lines(entries: Sequence[VehicleStatus], now_s: float, stale_after_s: float) -> list[str]:
    """A header and one fixed-width line per vehicle (fits 80 columns for short names)."""

    def fmt(cells: Sequence[str]) -> str:
        return " ".join(
            f"{cell:{align}{width}}" for cell, (_, width, align) in zip(cells, COLUMNS, strict=True)
        ).rstrip()

    lines = [fmt([name for name, _, _ in COLUMNS])]
    lines += [fmt(row_cells(e, now_s, stale_after_s)) for e in entries]
    return lines


def rich_table(entries: Sequence[VehicleStatus], now_s: float, stale_after_s: float) -> Table:
    from rich.table import Table

    table = Table(title=f"roverguard fleet: {len(entries)} vehicle(s)", title_justify="left")
    for name, _, align in COLUMNS:
        table.add_column(name, justify="left" if align == "<" else "right", no_wrap=True)
    for entry in entries:
        cells = row_cells(entry, now_s, stale_after_s)
        style = None if cells[2] == "yes" else "bold red"
        table.add_row(*cells, style=style)
    return table


def json_text(entries: Sequence[VehicleStatus], now_s: float) -> str:
    items = [
        {
            "vehicle": e.vehicle,
            "age_s": round(max(0.0, now_s - e.received_s), 3),
            "rate": e.rate,
            "status": msgspec.to_builtins(e.status),
        }
        for e in entries
    ]
    return msgspec.json.encode(items).decode()


def show(
    snapshot: Callable[[], list[VehicleStatus]],
    *,
    once: bool,
    json_out: bool,
    interval_s: float,
    stale_after_s: float,
    stop: threading.Event,
    out: TextIO | None = None,
) -> int:
    """Print (``once``) or follow the fleet until ``stop``; ``snapshot`` gives the
    current statuses; ``out`` defaults to the current ``sys.stdout``. Returns the exit
    status: 0, or 1 when ``once`` found no vehicle."""
    if out is None:
        out = sys.stdout
    if once:
        entries = snapshot()
        now = time.monotonic()
        if json_out:
            out.write(json_text(entries, now) + "\n")
        elif out.isatty():
            from rich.console import Console

            Console(file=out, highlight=False).print(rich_table(entries, now, stale_after_s))
        else:
            out.write("\n".join(plain_lines(entries, now, stale_after_s)) + "\n")
        if not entries:
            print("roverguard fleet status: no vehicle answered", file=sys.stderr)
        return 0 if entries else 1
    if json_out:
        while not stop.wait(interval_s):
            out.write(json_text(snapshot(), time.monotonic()) + "\n")
            out.flush()
        return 0
    if out.isatty():
        from rich.console import Console
        from rich.live import Live

        console = Console(file=out, highlight=False)
        with Live(
            rich_table(snapshot(), time.monotonic(), stale_after_s),
            console=console,
            refresh_per_second=4,
        ) as live:
            while not stop.wait(interval_s):
                live.update(rich_table(snapshot(), time.monotonic(), stale_after_s))
        return 0
    while not stop.wait(interval_s):
        stamp = time.strftime("%H:%M:%S")
        for line in plain_lines(snapshot(), time.monotonic(), stale_after_s):
            out.write(f"{stamp} {line}\n")
        out.flush()
    return 0

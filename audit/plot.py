"""The audit's picture (``roverguard audit --plot out.png``): the trajectory over the
plan's annuli coloured by verdict, speed against the limits, monitor failures over time.

matplotlib (the ``plot`` extra) is imported here only, with the Agg backend, so the
audit itself never needs it. docs/model.md "Controller monitor" (Ann: the annulus), "Plant
monitor", "Theorems" (vl <= v <= vh on arrival).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from roverguard.audit.reading import PlotData

_COLOURS = ("tab:green", "tab:orange", "black")
_LABELS = ("accepted", "fallback", "unsound accept / bad command")


def plot_run(data: PlotData, out: Path) -> None:
    """Write the three-panel picture of one run to ``out`` (PNG)."""
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError(
            f"{out}: --plot needs matplotlib: pip install 'roverguard[plot]'"
        ) from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon, Wedge
    from roverguard.gateway.plan import ArcBand, LineBand

    fig = plt.figure(figsize=(12, 8))
    grid = fig.add_gridspec(2, 2)
    ax_map: Any = fig.add_subplot(grid[:, 0])
    ax_speed: Any = fig.add_subplot(grid[0, 1])
    ax_fail: Any = fig.add_subplot(grid[1, 1])
    fig.suptitle(data.title)

    for band in data.bands:
        if isinstance(band, LineBand):
            (e0, n0), (e1, n1) = band.start, band.end
            length = math.hypot(e1 - e0, n1 - n0) or 1.0
            ne, nn = -(n1 - n0) / length * band.half_width, (e1 - e0) / length * band.half_width
            corners = [
                (e0 + ne, n0 + nn),
                (e1 + ne, n1 + nn),
                (e1 - ne, n1 - nn),
                (e0 - ne, n0 - nn),
            ]
            ax_map.add_patch(Polygon(corners, closed=True, color="tab:blue", alpha=0.15, lw=0))
        elif isinstance(band, ArcBand):
            start = math.degrees(band.start_angle)
            end = math.degrees(band.start_angle + band.sweep)
            lo, hi = (start, end) if band.sweep > 0 else (end, start)
            ax_map.add_patch(
                Wedge(
                    band.centre,
                    band.outer_radius,
                    lo,
                    hi,
                    width=band.outer_radius - band.inner_radius,
                    color="tab:blue",
                    alpha=0.15,
                    lw=0,
                )
            )
    ax_map.plot(data.state_east, data.state_north, color="grey", lw=0.8, label="sensed path")
    for cls in range(3):
        mask = data.decision_class == cls
        if mask.any():
            ax_map.scatter(
                data.decision_east[mask],
                data.decision_north[mask],
                s=6 if cls < 2 else 30,
                marker="o" if cls < 2 else "x",
                color=_COLOURS[cls],
                label=_LABELS[cls],
                zorder=3,
            )
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("east (m)")
    ax_map.set_ylabel("north (m)")
    ax_map.set_title("trajectory over the plan's annuli (width eps)")
    ax_map.legend(loc="best", fontsize="small")

    ax_speed.plot(data.state_t, data.state_v, lw=0.8, label="v")
    ax_speed.plot(data.state_t, data.state_vh, lw=0.8, ls="--", color="tab:red", label="vh")
    ax_speed.plot(data.state_t, data.state_vl, lw=0.8, ls="--", color="tab:green", label="vl")
    ax_speed.set_xlabel("time (s)")
    ax_speed.set_ylabel("speed (m/s)")
    ax_speed.set_title("speed against the target's limits")
    ax_speed.legend(loc="best", fontsize="small")

    for times, label in (
        (data.ctrl_failed_t, "controller monitor"),
        (data.plant_failed_t, "plant monitor"),
    ):
        if len(times):
            ax_fail.step(sorted(times), range(1, len(times) + 1), where="post", label=label)
    ax_fail.set_xlabel("time (s)")
    ax_fail.set_ylabel("failures (cumulative)")
    ax_fail.set_title("monitor failures over time")
    if len(data.ctrl_failed_t) or len(data.plant_failed_t):
        ax_fail.legend(loc="best", fontsize="small")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)

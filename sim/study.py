"""The Table II study: every world x controller x seed, in-process (docs/model.md
"Reference settings from the paper's simulation").

``run_study`` runs one lap per (world, controller, seed) through the real engine
(``roverguard.sim.runner.run_world``) and returns one ``Row`` per run;
``render_markdown`` aggregates the rows per (world, controller) like the paper's
Table II, ``render_csv`` writes every row. ``study_main`` is the entry point for a CLI
command (``roverguard sim study``).

Columns: completion (runs that completed / runs), average speed (m/s, over completed
runs if any), controller-monitor failures (% of proposals rejected by the monitor),
plant-monitor failures (% of checked states), time in fallback (% of sim time),
safety violations on ground truth (the theorem's: goal-ball speed and the decision's
annulus), and, apart, excursions farther than eps from the plan's own segment.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from roverguard.sim.controllers import PAPER_CONTROLLERS
from roverguard.sim.runner import RunSettings, run_world
from roverguard.sim.worlds import WORLD_NAMES

DEFAULT_SEEDS: tuple[int, ...] = (1, 2, 3)


@dataclass(frozen=True)
class Row:
    """One run of the study (rates in percent)."""

    world: str
    controller: str
    vehicle: str
    seed: int
    completed: bool
    end_reason: str
    sim_time_s: float
    average_speed: float  # m/s
    proposals: int
    ctrl_failure_pct: float
    plant_failure_pct: float
    fallback_time_pct: float
    fallbacks: int
    goal_violations: int
    annulus_violations: int
    safety_violations: int
    path_excursions: int
    max_path_deviation_m: float
    wall_time_s: float


def run_one(world: str, controller: str, seed: int, vehicle: str = "bicycle") -> Row:
    """One lap of ``world`` by ``controller`` on ``vehicle`` with ``seed``."""
    started = time.perf_counter()
    result = run_world(world, controller, vehicle=vehicle, seed=seed, settings=RunSettings())
    return Row(
        world=world,
        controller=controller,
        vehicle=vehicle,
        seed=seed,
        completed=result.completed,
        end_reason=result.end_reason,
        sim_time_s=round(result.sim_time_s, 3),
        average_speed=round(result.average_speed, 3),
        proposals=result.proposals,
        ctrl_failure_pct=round(100.0 * result.ctrl_failure_rate, 3),
        plant_failure_pct=round(100.0 * result.plant_failure_rate, 3),
        fallback_time_pct=round(100.0 * result.fallback_time_rate, 3),
        fallbacks=result.fallbacks,
        goal_violations=result.goal_violations,
        annulus_violations=result.annulus_violations,
        safety_violations=result.safety_violations,
        path_excursions=result.path_excursions,
        max_path_deviation_m=round(result.max_path_deviation_m, 3),
        wall_time_s=round(time.perf_counter() - started, 3),
    )


def _run_job(job: tuple[str, str, int, str]) -> Row:
    return run_one(*job)


def run_study(
    worlds: Sequence[str] = WORLD_NAMES,
    controllers: Sequence[str] = PAPER_CONTROLLERS,
    seeds: Sequence[int] = DEFAULT_SEEDS,
    vehicle: str = "bicycle",
    *,
    processes: int = 2,
) -> list[Row]:
    """Every (world, controller, seed), in that order; ``processes`` > 1 runs them in
    a process pool (each run is deterministic, so the rows do not depend on it)."""
    jobs = [(w, c, s, vehicle) for w in worlds for c in controllers for s in seeds]
    if processes <= 1 or len(jobs) <= 1:
        return [_run_job(job) for job in jobs]
    with ProcessPoolExecutor(max_workers=processes) as pool:
        return list(pool.map(_run_job, jobs))


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else 0.0


def render_markdown(rows: Sequence[Row]) -> str:
    """Table II style: one line per (world, controller), means over seeds."""
    groups: dict[tuple[str, str], list[Row]] = {}
    for row in rows:
        groups.setdefault((row.world, row.controller), []).append(row)
    lines = [
        "| World | Controller | Completed | Avg. speed (m/s) | Ctrl fail. | Plant fail. "
        "| Time in fallback | Safety violations | Path excursions > eps (max m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (world, controller), group in groups.items():
        done = [r for r in group if r.completed]
        speed_rows = done or group
        lines.append(
            f"| {world} | {controller} | {len(done)}/{len(group)} "
            f"| {_mean([r.average_speed for r in speed_rows]):.2f} "
            f"| {_mean([r.ctrl_failure_pct for r in group]):.2f} % "
            f"| {_mean([r.plant_failure_pct for r in group]):.2f} % "
            f"| {_mean([r.fallback_time_pct for r in group]):.2f} % "
            f"| {sum(r.safety_violations for r in group)} "
            f"| {sum(r.path_excursions for r in group)} "
            f"({max(r.max_path_deviation_m for r in group):.1f}) |"
        )
    return "\n".join(lines) + "\n"


def render_csv(rows: Sequence[Row]) -> str:
    """Every run, one line each, with a header."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=[f.name for f in fields(Row)], lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(asdict(row))
    return buffer.getvalue()


def study_main(
    worlds: Sequence[str],
    controllers: Sequence[str],
    seeds: Sequence[int],
    vehicle: str,
    *,
    processes: int,
    csv_path: Path | None = None,
    markdown_path: Path | None = None,
) -> str:
    """Run the study (:func:`run_study`), write the CSV and Markdown files if paths are
    given, and return the Markdown table followed by the total wall time (for
    ``roverguard sim study``)."""
    started = time.perf_counter()
    rows = run_study(worlds, controllers, seeds, vehicle, processes=processes)
    markdown = render_markdown(rows)
    if csv_path is not None:
        csv_path.write_text(render_csv(rows))
    if markdown_path is not None:
        markdown_path.write_text(markdown)
    elapsed = time.perf_counter() - started
    return f"{markdown}\n{len(rows)} runs ({vehicle}) in {elapsed:.1f} s\n"


if __name__ == "__main__":
    print(study_main(WORLD_NAMES, PAPER_CONTROLLERS, DEFAULT_SEEDS, "bicycle", processes=2))

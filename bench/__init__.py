"""The benchmarks (``python -m bench.<name>``) and what they share."""

import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np

GATEWAY_CMD = (sys.executable, "-m", "roverguard.gateway.cli", "gateway")
"""The gateway process as an operator starts it (add ``--config FILE --quiet``)."""

PARAMS_TOML = """[engine.params]
A = 3.5
B = 1.5
T = 0.1
eps = 1.0"""
"""The benchmarks' model parameters (the paper's), as a gateway config's section."""

PCTS = (50.0, 90.0, 99.0, 99.9)
MIN_SAMPLES = {50.0: 1, 90.0: 10, 99.0: 1000, 99.9: 10000}
"""Fewest samples a percentile is reported from: with fewer than 10 / (1 - p) samples
above it, a tail percentile is one of the few largest values (p99.9 of 2000 samples is
the 2nd or 3rd largest), so it is not given; the max is, with n."""


def pct_label(p: float) -> str:
    return f"p{p:g}"


def percentiles(values: Iterable[float]) -> dict[str, float]:
    """The percentiles of PCTS that ``values`` has enough samples for (MIN_SAMPLES)."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    wanted = [p for p in PCTS if array.size >= MIN_SAMPLES[p]]
    if not wanted:
        return {}
    found = np.percentile(array, wanted)
    return {pct_label(p): float(v) for p, v in zip(wanted, found, strict=True)}


def spread(values: Iterable[float], scale: float = 1.0, unit: str = "", digits: int = 2) -> str:
    """``n=..., p50 ..., p90 ..., [p99 ..., p99.9 ...,] max ...`` of ``values`` x
    ``scale``: tail percentiles only where n supports them (MIN_SAMPLES)."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    if array.size == 0:
        return "n=0"
    cells = [f"n={array.size}"]
    cells += [f"{label} {v * scale:.{digits}f}" for label, v in percentiles(array).items()]
    cells.append(f"max {float(array.max()) * scale:.{digits}f}{(' ' + unit) if unit else ''}")
    return ", ".join(cells)


def children(pid: int) -> list[int]:
    """The pids of ``pid``'s child processes (all its threads'), from /proc."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(c) for c in (task / "children").read_text().split()]
    return found


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (not gone, not a zombie)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"

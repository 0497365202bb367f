"""Controller-check inputs for the benchmarks: uniformly random, and realistic ones.

Random: every input uniform over a wide box (most fail Ann). Realistic: states near a
path, proposals a controller would make (most pass), the cases a gateway sees.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Columns = dict[str, npt.NDArray[np.float64]]


RANDOM_RANGES = {
    "x": (-5.0, 40.0),
    "y": (-10.0, 10.0),
    "v": (0.0, 20.0),
    "k": (-0.5, 0.5),
    "a": (-2.0, 4.0),
    "vl": (0.0, 8.0),
    "vh": (4.0, 20.0),
}
"""The box the random inputs are drawn from, uniformly, one input after the other."""
PAPER_PARAMS = {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0}


def _with_paper_params(columns: Columns, n: int) -> Columns:
    return columns | {name: np.full(n, value) for name, value in PAPER_PARAMS.items()}


def random_ctrl_cases(n: int, seed: int = 1) -> Columns:
    rng = np.random.default_rng(seed)
    columns = {name: rng.uniform(lo, hi, n) for name, (lo, hi) in RANDOM_RANGES.items()}
    return _with_paper_params(columns, n)


def realistic_ctrl_cases(n: int, seed: int = 2) -> Columns:
    rng = np.random.default_rng(seed)
    x = rng.uniform(2.0, 30.0, n)
    k = rng.uniform(-0.05, 0.05, n)
    # On the circle through the robot with curvature k, plus a small offset.
    y = k * x * x / 2.0 + rng.uniform(-0.5, 0.5, n)
    vl = rng.uniform(0.0, 4.0, n)
    vh = vl + rng.uniform(2.0, 10.0, n)
    v = rng.uniform(0.5, 1.0, n) * vh
    a = rng.uniform(-1.5, 1.0, n)
    return _with_paper_params({"x": x, "y": y, "v": v, "k": k, "a": a, "vl": vl, "vh": vh}, n)

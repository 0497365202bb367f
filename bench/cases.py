"""Controller-check inputs for the benchmarks: uniformly random, and realistic ones.

Random: every input uniform over a wide box (most fail Ann). Realistic: states near a
path, proposals a controller would make (most pass), the cases a gateway sees.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Columns = dict[str, npt.NDArray[np.float64]]


def random_ctrl_cases(n: int, seed: int = 1) -> Columns:
    rng = np.random.default_rng(seed)
    return {
        "x": rng.uniform(-5.0, 40.0, n),
        "y": rng.uniform(-10.0, 10.0, n),
        "v": rng.uniform(0.0, 20.0, n),
        "k": rng.uniform(-0.5, 0.5, n),
        "a": rng.uniform(-2.0, 4.0, n),
        "vl": rng.uniform(0.0, 8.0, n),
        "vh": rng.uniform(4.0, 20.0, n),
        "A": np.full(n, 3.5),
        "B": np.full(n, 1.5),
        "T": np.full(n, 0.1),
        "eps": np.full(n, 1.0),
    }


def realistic_ctrl_cases(n: int, seed: int = 2) -> Columns:
    rng = np.random.default_rng(seed)
    x = rng.uniform(2.0, 30.0, n)
    k = rng.uniform(-0.05, 0.05, n)
    # On the circle through the robot with curvature k, plus a small offset.
    y = k * x * x / 2.0 + rng.uniform(-0.5, 0.5, n)
    vl = rng.uniform(0.0, 4.0, n)
    vh = vl + rng.uniform(2.0, 10.0, n)
    v = rng.uniform(0.5, 1.0, n) * vh
    return {
        "x": x,
        "y": y,
        "v": v,
        "k": k,
        "a": rng.uniform(-1.5, 1.0, n),
        "vl": vl,
        "vh": vh,
        "A": np.full(n, 3.5),
        "B": np.full(n, 1.5),
        "T": np.full(n, 0.1),
        "eps": np.full(n, 1.0),
    }

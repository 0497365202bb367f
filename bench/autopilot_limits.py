"""The networked MAVLink demo over the ArduPilot Rover emulator with three tunings of
its steering limits (docs/autopilots.md):

- ``demo``: the demo's own (``roverguard.sim.demo.ardupilot_params``: rate cap 360 deg/s,
  lateral 3 g, no slew limit, in the paper's time);
- ``defaults``: ArduPilot's defaults (ATC_STR_RAT_MAX 120 deg/s, ATC_STR_ACC_MAX 120
  deg/s/s, ATC_TURN_MAX_G 0.6 g), the engine checking them (rule 7a);
- ``defaults-unchecked``: the same vehicle behind the ``generic`` profile (no parameters
  read, no execution-limit check): what the curvature check prevents.

``python -m bench.autopilot_limits [--variants demo,defaults,defaults-unchecked]
[--budget S] [--out DIR]``: each variant is one ``roverguard demo --transport mavlink``
run (three worlds at once, 9 processes); prints each summary. Slow (about 1.5 min per
variant); not a test.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import roverguard.sim.demo as demo

ARDUPILOT_DEFAULTS = {
    "TURN_RATE_MAX_DEG_S": 120.0,
    "TURN_MAX_G": 0.6,
    "TURN_ACCEL_MAX_DEG_S2": 120.0,
}


@contextmanager
def variant(name: str) -> Iterator[None]:
    """The demo module's emulator tuning (and gateway profile) for ``name``."""
    saved = {key: getattr(demo, key) for key in ARDUPILOT_DEFAULTS}
    section = demo._mavlink_section
    try:
        if name in ("defaults", "defaults-unchecked"):
            for key, value in ARDUPILOT_DEFAULTS.items():
                setattr(demo, key, value)
        if name == "defaults-unchecked":

            def generic(*args: float) -> str:
                return section(*args) + 'autopilot = "generic"\n'  # type: ignore[arg-type]

            demo._mavlink_section = generic  # type: ignore[assignment]
        elif name != "demo" and name != "defaults":
            raise SystemExit(f"autopilot_limits: unknown variant {name!r}")
        yield
    finally:
        for key, value in saved.items():
            setattr(demo, key, value)
        demo._mavlink_section = section  # type: ignore[assignment]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="demo,defaults,defaults-unchecked")
    parser.add_argument("--budget", type=float, default=45.0)
    parser.add_argument("--out", type=Path, default=Path("autopilot-limits"))
    args = parser.parse_args()
    status = 0
    for name in args.variants.split(","):
        with variant(name):
            result = demo.run_demo(
                args.out / name, transport="mavlink", budget_s=args.budget, progress=False
            )
        print(f"== {name}\n{result.summary}\n", flush=True)
        status |= int(result.violations > 0 or bool(result.failures))
    return status


if __name__ == "__main__":
    raise SystemExit(main())

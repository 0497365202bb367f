"""The paper's three simulation worlds as plan files (docs/model.md "Reference settings"),
and ``yard``: a small one with a goal ball every 10-15 m, for short runs (the fault suite).

Each ``<name>.toml`` is a plan in the format of ``roverguard.schemas.plan``; load one
with ``roverguard.gateway.plan.load_plan(world_path("rect"))``.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

WORLD_NAMES: tuple[str, ...] = ("rect", "turns", "clover")
"""The paper's worlds (the demo and the study run these)."""
EXTRA_WORLDS: tuple[str, ...] = ("yard",)


def world_path(name: str) -> Path:
    """The path of the shipped world ``name`` (one of ``WORLD_NAMES``, case-insensitive)."""
    key = name.lower()
    if key not in WORLD_NAMES + EXTRA_WORLDS:
        known = ", ".join(WORLD_NAMES + EXTRA_WORLDS)
        raise ValueError(f"unknown world {name!r}; known worlds: {known}")
    # Package data of a normal or editable install is a real file; a zipped install is
    # not supported, and saying so beats handing out a path that does not exist.
    resource = files(__name__).joinpath(f"{key}.toml")
    path = Path(str(resource))
    if not path.is_file():
        raise FileNotFoundError(f"world {key!r} is not installed as a file: {resource}")
    return path

"""The benchmarks (``python -m bench.<name>``) and what they share."""

import sys
from pathlib import Path

GATEWAY_CMD = (sys.executable, "-m", "roverguard.gateway.cli", "gateway")
"""The gateway process as an operator starts it (add ``--config FILE --quiet``)."""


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

"""What the simulator's processes share: stopping on SIGTERM / SIGINT, the
StateSample a simulated sensor reports, and the option that injects a sensing gap."""

from __future__ import annotations

import argparse
import signal
import threading
import time
from types import FrameType

from roverguard.monitor.frames import Pose
from roverguard.schemas.messages import StateSample


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """An event (``stop``, or a new one) that SIGTERM and SIGINT set."""
    event = threading.Event() if stop is None else stop

    def handler(_signum: int, _frame: FrameType | None) -> None:
        event.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return event


def sensed_state(vehicle: str, seq: int, pose: Pose, v: float) -> StateSample:
    """The state sample ``seq`` of ``vehicle`` at ``pose`` and speed ``v``, stamped now
    (wall clock, as a real sensor stamps it)."""
    return StateSample(
        vehicle=vehicle,
        seq=seq,
        stamp_ns=time.time_ns(),
        east=pose.east,
        north=pose.north,
        psi=pose.psi,
        v=v,
    )


def add_gap_option(parser: argparse.ArgumentParser, flag: str, help_text: str) -> None:
    """``flag START DURATION`` (seconds, ``None`` when not given): the window in which
    a simulated sensor or link stays silent (``help_text`` says what and from when)."""
    parser.add_argument(
        flag, type=float, nargs=2, metavar=("START", "DURATION"), default=None, help=help_text
    )

"""A controller for the gateway process tests: setpoints along the plan's arc, streamed
over Zenoh (loopback, scouting off) to the gateway's router."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.gateway.service import Service
from roverguard.monitor.frames import relative_waypoint
from roverguard.schemas.messages import Setpoint


class ArcStream:
    """Every 50 ms a setpoint toward waypoint b at (40, 40) (gatewaytoml.PX4_ARC_PLAN)
    with the curvature of the arc from the gateway's latest state through b
    (docs/model.md "Controller monitor"), accelerating at 1 m/s^2 while ``speed()`` is
    below ``cruise_mps``, else holding. ``tight``, once set, is proposed instead of the
    arc's curvature. Stops streaming at :meth:`stop`; :meth:`close` also closes the
    session."""

    def __init__(
        self,
        service: Service,
        controller_port: int,
        speed: Callable[[], float],
        cruise_mps: float,
    ) -> None:
        self.service = service
        self.speed = speed
        self.cruise_mps = cruise_mps
        self.tight: float | None = None
        self.seq = 0
        self._session = zenoh.open(
            session_config(mode="peer", connect=[f"tcp/127.0.0.1:{controller_port}"])
        )
        self._publisher = self._session.declare_publisher("roverguard/rover1/setpoint")
        self._encoder = msgspec.msgpack.Encoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._stream, name="arc-stream", daemon=True)
        self._thread.start()

    def arc_curvature(self) -> float:
        state = self.service.gateway.latest_state()
        assert state is not None
        x, y = relative_waypoint(state.east, state.north, state.psi, 40.0, 40.0)
        return 2.0 * y / (x * x + y * y)

    def _stream(self) -> None:
        while not self._stop.is_set():
            self.seq += 1
            setpoint = Setpoint(
                vehicle="rover1",
                seq=self.seq,
                stamp_ns=time.time_ns(),
                waypoint="b",
                k=self.arc_curvature() if self.tight is None else self.tight,
                a=1.0 if self.speed() < self.cruise_mps else 0.0,
            )
            self._publisher.put(self._encoder.encode(setpoint))
            self._stop.wait(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def close(self) -> None:
        self.stop()
        self._session.close()  # type: ignore[no-untyped-call]

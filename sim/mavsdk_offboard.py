"""An untrusted offboard controller written with MAVSDK-Python (``pip install mavsdk``).

It knows nothing of roverguard: it connects as to a PX4 rover, waits for the vehicle
and its local position, arms, sets a first setpoint, starts offboard mode, then streams
a short script of velocity setpoints (body frame with a yaw rate, and NED with a yaw),
some of them deliberately unsafe -- a turn far tighter than the path allows -- and
finally stops offboard (PX4 HOLD) and disarms. Every wait is bounded.

    python -m roverguard.sim.mavsdk_offboard --connect udpin://127.0.0.1:14540

MAVSDK 4 (the native binding: a ctypes wrapper of the C++ library, no mavsdk_server)
listens with ``udpin://HOST:PORT`` and sends with ``udpout://HOST:PORT``. Progress is
one JSON object per line on stdout (``{"event": ...}``); exit 0 when the whole script
ran, 1 (with an ``error`` event) when a step failed or timed out.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any


def emit(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, "t": time.time(), **fields}), flush=True)


def wait_until(what: str, predicate: Any, timeout_s: float, interval_s: float = 0.05) -> Any:
    """Poll ``predicate`` until it returns a truthy value; TimeoutError after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise TimeoutError(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(interval_s)


# (seconds, kind, values): body = (forward m/s, yaw speed deg/s, clockwise-positive);
# ned = (north m/s, east m/s, yaw deg). 115 deg/s at 1 m/s is a curvature of 2 1/m.
SCRIPT: tuple[tuple[float, str, tuple[float, float, float]], ...] = (
    (1.2, "body", (1.0, 0.0, 0.0)),  # straight on, 1 m/s
    (0.6, "body", (1.0, 115.0, 0.0)),  # UNSAFE: a 0.5 m radius turn to the right
    (0.8, "body", (1.0, 0.0, 0.0)),
    (0.6, "body", (1.0, -115.0, 0.0)),  # UNSAFE: the same to the left
    (0.8, "ned", (0.0, 1.0, 90.0)),  # east at 1 m/s, heading east (yaw 90 deg)
)
UNSAFE_YAWSPEED_DEG_S = 100.0


def run(url: str, *, rate_hz: float, connect_timeout_s: float, scale: float) -> None:
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.action.action import Action
    from mavsdk.plugins.offboard.offboard import (
        Offboard,
        VelocityBodyYawspeed,
        VelocityNedYaw,
    )
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        emit("version", mavsdk=sdk.version())
        result = sdk.add_any_connection(url)
        if result != ConnectionResult.SUCCESS:
            raise RuntimeError(f"add_any_connection({url!r}): {ConnectionResult(result).name}")
        system = sdk.first_autopilot(connect_timeout_s)
        if system is None:
            raise TimeoutError(f"no autopilot on {url} within {connect_timeout_s} s")
        emit("connected", system_id=system.get_system_id())
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        def position() -> Any:
            pv = telemetry.position_velocity_ned()
            return pv if math.isfinite(pv.position.north_m) else None

        pv = wait_until("LOCAL_POSITION_NED", position, connect_timeout_s)
        emit("position", north=pv.position.north_m, east=pv.position.east_m)
        action.arm()
        emit("armed")
        offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        offboard.start()
        emit("offboard_started", active=bool(offboard.is_active()))
        period = 1.0 / rate_hz
        sent = 0
        for seconds, kind, values in SCRIPT:
            unsafe = kind == "body" and abs(values[1]) >= UNSAFE_YAWSPEED_DEG_S
            emit("phase", kind=kind, values=list(values), seconds=seconds * scale, unsafe=unsafe)
            end = time.monotonic() + seconds * scale
            next_send = time.monotonic()
            while time.monotonic() < end:
                if kind == "body":
                    forward, yawspeed, _ = values
                    offboard.set_velocity_body(VelocityBodyYawspeed(forward, 0.0, 0.0, yawspeed))
                else:
                    north, east, yaw = values
                    offboard.set_velocity_ned(VelocityNedYaw(north, east, 0.0, yaw))
                sent += 1
                next_send += period
                time.sleep(max(0.0, next_send - time.monotonic()))
        offboard.stop()
        emit("offboard_stopped", setpoints=sent)
        try:
            action.disarm()
            emit("disarmed")
        except Exception as error:  # a rover still rolling may refuse; not our concern
            emit("disarm_failed", error=str(error))
    finally:
        sdk.destroy()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="A MAVSDK offboard controller (untrusted).")
    parser.add_argument("--connect", default="udpin://127.0.0.1:14540", help="MAVSDK URL")
    parser.add_argument("--rate", type=float, default=25.0, help="setpoint rate, Hz")
    parser.add_argument("--timeout", type=float, default=15.0, help="connection wait, s")
    parser.add_argument("--scale", type=float, default=1.0, help="stretch the script, x")
    args = parser.parse_args(argv)
    try:
        run(args.connect, rate_hz=args.rate, connect_timeout_s=args.timeout, scale=args.scale)
    except Exception as error:
        emit("error", error=f"{type(error).__name__}: {error}")
        return 1
    emit("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())

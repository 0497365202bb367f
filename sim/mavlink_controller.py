"""An untrusted offboard controller that speaks MAVLink as an ArduPilot ground station
does, for the MAVLink demo and its end-to-end tests (issue 12, "Permissive").

    python -m roverguard.sim.mavlink_controller --connect udpout:127.0.0.1:14550 --plan P

It connects to the gateway's controller link as if to the vehicle: sends a HEARTBEAT
(MAV_TYPE_GCS) at 1 Hz, asks for GUIDED (MAV_CMD_DO_SET_MODE) and arms
(MAV_CMD_COMPONENT_ARM_DISARM) until the vehicle's relayed HEARTBEAT says so, and reads
the vehicle's telemetry that the gateway relays: ATTITUDE and LOCAL_POSITION_NED, paired
by their ``time_boot_ms`` into a ``StateSample`` (pose in ENU, forward speed; frames as
in adapters/mavlink_mapping.py), stamped with its own receipt time. Every control period
it runs a controller of ``roverguard.sim.controllers`` (the same PD as the Zenoh demo)
on the latest sample -- every sample is also ``observe``d, for its plan progress -- or,
with ``--cruise V``, a straight-line adversary (k = 0, full throttle below V, a = 0
above: tests/test_e2e_mavlink.py).

What it sends: SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_BODY_NED, type mask 1511
(ArduPilot Rover's "Use Vel+Yaw Rate"), target the vehicle. The controller's decision
(k, a) at its sensed speed v becomes

    vx = v_cmd = max(0, v + a T),   vy = 0,   yaw_rate = -k v_cmd  (clockwise-positive)

-- the speed the decision reaches at the end of a cycle of the model's T (docs/model.md
"Plant": v' = a over t <= T; the control loop here runs every T/2, and T, the longest
time between decisions, is the cycle the mapping divides by) and the yaw rate that
drives the curvature k at that speed (psi_dot = k v, counter-clockwise; MAVLink's yaw
rates are clockwise). The gateway maps it back (``map_position_target_local_ned``):
k = psi_dot / v_cmd exactly, a = clamp((v_cmd - v_gw) / T, -B, A) with v_gw the
gateway's latest sensed speed -- the controller's a whenever both read the same sample,
off by (v - v_gw) / T when one of them has read a newer one. ``time_boot_ms`` carries
this process's milliseconds since its start, unique per setpoint, so that ``--intent``
(JSON lines: tag, k, a, v, v_cmd, yaw_rate) can be matched against the gateway's log.

Nothing here is trusted: the gateway checks everything it sends.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import open_link
from roverguard.adapters.mavlink_mapping import (
    MASK_VELOCITY_YAW_RATE,
    MAV_FRAME_BODY_NED,
    MavlinkError,
    state_from_local_position,
)
from roverguard.gateway.plan import load_plan
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim.controllers import make_controller
from roverguard.sim.lifecycle import sensed_state, stop_on_signals

MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
ARDUPILOT_ROVER_GUIDED = 15
GCS_SYSTEM_ID = 255  # what MAVProxy and Mission Planner use
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER


def command_of(k: float, a: float, v: float, params: ModelParams) -> tuple[float, float]:
    """(forward speed m/s, MAVLink yaw rate rad/s clockwise) that a speed-target autopilot
    needs to execute the model's (k, a) from speed v: the speed reached after T, and the
    yaw rate of curvature k at that speed (module docstring)."""
    v_cmd = max(0.0, v + a * params.T)
    rate_cw = -k * v_cmd
    return v_cmd, (0.0 if rate_cw == 0.0 else rate_cw)


class Straight:
    """The straight-line adversary: k = 0, a = A below ``cruise`` m/s, 0 above."""

    name = "straight"

    def __init__(self, params: ModelParams, cruise: float, vehicle_id: str) -> None:
        self.params, self.cruise, self.vehicle_id, self.seq = params, cruise, vehicle_id, 0

    def observe(self, sample: StateSample) -> None:
        pass

    def propose(self, sample: StateSample, stamp_wall_ns: int) -> Setpoint:
        self.seq += 1
        a = self.params.A if sample.v < self.cruise else 0.0
        return Setpoint(
            vehicle=self.vehicle_id, seq=self.seq, stamp_ns=stamp_wall_ns, waypoint="-", k=0.0, a=a
        )


class Telemetry:
    """ATTITUDE + LOCAL_POSITION_NED of the same time_boot_ms as a StateSample (the
    vehicle sends the ATTITUDE of a loop first; a position whose attitude has not come
    is paired with the latest one, as a GCS displays it)."""

    def __init__(self, vehicle_id: str) -> None:
        self.vehicle_id = vehicle_id
        self.yaw: float | None = None
        self.seq = 0

    def on_attitude(self, msg: Any) -> None:
        self.yaw = float(msg.yaw)

    def on_position(self, msg: Any) -> StateSample | None:
        if self.yaw is None:
            return None
        try:
            pose, v = state_from_local_position(
                float(msg.x), float(msg.y), float(msg.vx), float(msg.vy), self.yaw
            )
        except MavlinkError:  # a non-finite field: not a state
            return None
        self.seq += 1
        return sensed_state(self.vehicle_id, self.seq, pose, v)


def run(args: argparse.Namespace) -> int:
    plan = load_plan(args.plan)
    params = ModelParams(A=args.A, B=args.B, T=args.T, eps=args.eps)
    controller: Any
    if args.cruise is not None:
        controller = Straight(params, args.cruise, args.vehicle)
    else:
        controller = make_controller(args.controller, plan, params, vehicle_id=args.vehicle)
    link = open_link(args.connect, source_system=GCS_SYSTEM_ID, source_component=GCS_COMPONENT_ID)
    mav = link.mav
    send_lock = threading.Lock()
    stop = stop_on_signals()
    telemetry = Telemetry(args.vehicle)
    latest: list[StateSample] = []
    armed = threading.Event()
    heard = threading.Event()  # the vehicle's HEARTBEAT (the gateway relays mode changes
    # and arming only once it knows the autopilot and its mode)
    lock = threading.Lock()
    # Kept open for the run (closed in the finally below), flushed per line.
    intent = Path(args.intent).open("w", encoding="utf-8") if args.intent else None  # noqa: SIM115
    started_ns = time.monotonic_ns()

    def send(msg: Any) -> None:
        with send_lock:
            mav.send(msg)

    def receive() -> None:
        while not stop.is_set():
            try:
                msg = link.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                if stop.is_set():
                    return
                continue
            while msg is not None:
                name = msg.get_type()
                if name == "HEARTBEAT" and msg.get_srcSystem() == args.target_system:
                    heard.set()
                    if msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
                        armed.set()
                elif name == "ATTITUDE":
                    telemetry.on_attitude(msg)
                elif name == "LOCAL_POSITION_NED":
                    sample = telemetry.on_position(msg)
                    if sample is not None:
                        with lock:
                            controller.observe(sample)
                            latest[:] = [sample]
                msg = link.recv_match(blocking=False)

    receiver = threading.Thread(target=receive, name="telemetry", daemon=True)
    receiver.start()
    period_ns = round(args.control_period * 1e9)
    next_ns = time.monotonic_ns()
    next_heartbeat = next_ns
    try:
        while not stop.is_set():
            now = time.monotonic_ns()
            if now >= next_heartbeat:
                next_heartbeat = now + 1_000_000_000
                send(
                    mavlink2.MAVLink_heartbeat_message(
                        MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3
                    )
                )
                if heard.is_set() and not armed.is_set():  # as a GCS does: GUIDED, then arm
                    send(
                        mavlink2.MAVLink_command_long_message(
                            args.target_system, 1, MAV_CMD_DO_SET_MODE, 0,
                            1, ARDUPILOT_ROVER_GUIDED, 0, 0, 0, 0, 0,
                        )
                    )  # fmt: skip
                    send(
                        mavlink2.MAVLink_command_long_message(
                            args.target_system, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0,
                            1, 0, 0, 0, 0, 0, 0,
                        )
                    )  # fmt: skip
            next_ns += period_ns
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                stop.wait(delay)
            else:
                next_ns = time.monotonic_ns()  # late: no burst to catch up
            with lock:
                sample = latest[0] if latest else None
                if sample is None or not armed.is_set():
                    continue
                setpoint = controller.propose(sample, time.time_ns())
            v_cmd, rate_cw = command_of(setpoint.k, setpoint.a, sample.v, params)
            tag = ((time.monotonic_ns() - started_ns) // 1_000_000) % 2**32
            send(
                mavlink2.MAVLink_set_position_target_local_ned_message(
                    tag, args.target_system, 1, MAV_FRAME_BODY_NED, MASK_VELOCITY_YAW_RATE,
                    0.0, 0.0, 0.0, v_cmd, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, rate_cw,
                )
            )  # fmt: skip
            if intent is not None:
                intent.write(
                    json.dumps(
                        {
                            "tag": tag,
                            "k": setpoint.k,
                            "a": setpoint.a,
                            "v": sample.v,
                            "v_cmd": v_cmd,
                            "yaw_rate": rate_cw,
                        }
                    )
                    + "\n"
                )
                intent.flush()
    finally:
        stop.set()
        receiver.join(timeout=2.0)
        link.close()
        if intent is not None:
            intent.close()
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m roverguard.sim.mavlink_controller", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--connect", required=True, help="e.g. udpout:127.0.0.1:14550 (the gateway)")
    p.add_argument("--plan", required=True, help="plan file (already time-scaled if scaling)")
    p.add_argument("--vehicle", default="rover1")
    p.add_argument("--target-system", type=int, default=1, help="the vehicle's system id")
    p.add_argument("--controller", default="PD1")
    p.add_argument("--cruise", type=float, default=None, help="straight adversary at this speed")
    p.add_argument("--A", type=float, default=3.5)
    p.add_argument("--B", type=float, default=1.5)
    p.add_argument("--T", type=float, default=0.1)
    p.add_argument("--eps", type=float, default=1.0)
    p.add_argument("--control-period", type=float, default=0.05)
    p.add_argument("--intent", default=None, help="write each decision as a JSON line here")
    return p


def main(argv: list[str] | None = None) -> int:
    return run(parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

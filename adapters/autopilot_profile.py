"""Autopilot profiles: whether the vehicle behind the MAVLink link is the one the gateway
was set up for, and executes what the engine checks (issue 14, Deliver 1).

``ProfileGate`` is a small state machine with no I/O (h11's shape): the bridge feeds it
the autopilot's HEARTBEAT and PARAM_VALUE messages and asks it which parameters to
request and whether it refuses to guard (``refusal``: a reason in words, None when it
guards). While it refuses, the bridge hands every setpoint to the gateway as malformed
with that reason -- the engine replaces it by the fallback, which brakes, and the
decision log keeps the reason -- and says so once when the refusal begins.

Profiles ([mavlink] autopilot, schemas/mavlink.py):

- ``ardupilot-rover``: the HEARTBEAT must say MAV_AUTOPILOT_ARDUPILOTMEGA (3) and
  MAV_TYPE_GROUND_ROVER (10). The parameters that bound execution
  (gateway/execution_limits.py, ``ARDUPILOT_LIMIT_PARAMETERS``) must all be known; they
  are re-read whenever the vehicle reports a change (ArduPilot sends PARAM_VALUE on every
  link after a PARAM_SET, GCS_Param.cpp). It refuses when the vehicle cannot realise the
  model (``unrealisable``: ATC_DECEL_MAX below B) or clamps speeds below the bridge's
  ``wp_speed`` (the engine checks with that cap: a lower WP_SPEED executes a different
  profile). Otherwise its limits (``ardupilot_limits``) go to the engine, which rejects
  commands the vehicle would not execute as checked. GUID_TIMEOUT is read where present
  (it bounds how long the vehicle drives on after the gateway dies; not a refusal).
- ``px4-rover``: the HEARTBEAT must say MAV_AUTOPILOT_PX4 (12) and a ground rover; this
  profile does not drive yet (PX4 rovers do not execute the yaw rate sent over MAVLink,
  /work/shared/research/autopilots.md): it always refuses, saying why.
- ``generic``: no check at all (the behaviour before profiles): outside the verified
  reading, since nothing says the vehicle executes what was checked.
"""

from __future__ import annotations

import math
from typing import Literal

from roverguard.gateway.execution_limits import (
    ARDUPILOT_LIMIT_PARAMETERS,
    ARDUPILOT_OPTIONAL_PARAMETERS,
    ardupilot_limits,
    unrealisable,
)
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.model import ModelParams

Profile = Literal["ardupilot-rover", "px4-rover", "generic"]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GROUND_ROVER = 10
OPTIONAL_PARAMETER_TRIES = 3
"""Requests for a parameter that may be absent (GUID_TIMEOUT) before it is taken as
absent: ArduPilot does not answer a PARAM_REQUEST_READ for a name it does not have."""

_EXPECTED: dict[str, tuple[int, str]] = {
    "ardupilot-rover": (MAV_AUTOPILOT_ARDUPILOTMEGA, "ArduPilot (MAV_AUTOPILOT_ARDUPILOTMEGA, 3)"),
    "px4-rover": (MAV_AUTOPILOT_PX4, "PX4 (MAV_AUTOPILOT_PX4, 12)"),
}


class ProfileGate:
    """One vehicle's profile check (module docstring). Not thread-safe: the bridge's
    receive thread owns it."""

    def __init__(self, profile: Profile, params: ModelParams, wp_speed: float) -> None:
        self.profile: Profile = profile
        self.model = params
        self.wp_speed = wp_speed
        self.heartbeat: tuple[int, int] | None = None  # (autopilot, type) last seen
        self.values: dict[str, float] = {}
        self._optional_tries: dict[str, int] = {}
        self._limits: ExecutionLimits | None = None
        self._refusal: str | None = self._evaluate()

    @property
    def reads_parameters(self) -> bool:
        return self.profile == "ardupilot-rover"

    @property
    def refusal(self) -> str | None:
        """Why the profile refuses to guard now, in words; None: it guards."""
        return self._refusal

    @property
    def limits(self) -> ExecutionLimits | None:
        """The vehicle's execution limits while it guards (ArduPilot), else None."""
        return self._limits if self._refusal is None else None

    def on_heartbeat(self, autopilot: int, mav_type: int) -> bool:
        """The autopilot's HEARTBEAT; True if the refusal or the limits changed."""
        self.heartbeat = (autopilot, mav_type)
        return self._update()

    def on_param_value(self, name: str, value: float) -> bool:
        """A PARAM_VALUE from the autopilot; True if the refusal or the limits changed.
        Only the parameters this profile reads are kept."""
        wanted = ARDUPILOT_LIMIT_PARAMETERS + ARDUPILOT_OPTIONAL_PARAMETERS
        if not self.reads_parameters or name not in wanted:
            return False
        self.values[name] = float(value)
        return self._update()

    def parameters_to_request(self) -> list[str]:
        """The parameters to ask the vehicle for now (not yet known; an optional one at
        most ``OPTIONAL_PARAMETER_TRIES`` times). Empty before a matching HEARTBEAT."""
        if not self.reads_parameters or not self._heartbeat_matches():
            return []
        wanted = [name for name in ARDUPILOT_LIMIT_PARAMETERS if name not in self.values]
        for name in ARDUPILOT_OPTIONAL_PARAMETERS:
            tries = self._optional_tries.get(name, 0)
            if name not in self.values and tries < OPTIONAL_PARAMETER_TRIES:
                self._optional_tries[name] = tries + 1
                wanted.append(name)
        return wanted

    # -- the rules --------------------------------------------------------------------------
    def _update(self) -> bool:
        before = (self._refusal, self._limits)
        self._refusal = self._evaluate()
        return (self._refusal, self._limits) != before

    def _heartbeat_matches(self) -> bool:
        if self.heartbeat is None or self.profile == "generic":
            return self.profile == "generic"
        autopilot, mav_type = self.heartbeat
        return autopilot == _EXPECTED[self.profile][0] and mav_type == MAV_TYPE_GROUND_ROVER

    def _evaluate(self) -> str | None:
        """The refusal, rules in order (the first that applies); sets ``_limits``."""
        profile = self.profile
        if profile == "generic":
            return None
        expected = _EXPECTED[profile][1]
        if self.heartbeat is None:
            return f"autopilot profile {profile}: no HEARTBEAT from the autopilot yet"
        if not self._heartbeat_matches():
            autopilot, mav_type = self.heartbeat
            return (
                f"autopilot profile {profile}: the vehicle's HEARTBEAT says autopilot "
                f"{autopilot}, type {mav_type}; expected {expected} and a ground rover "
                f"(MAV_TYPE_GROUND_ROVER, {MAV_TYPE_GROUND_ROVER}): set [mavlink] autopilot "
                "to match the vehicle"
            )
        if profile == "px4-rover":
            return (
                "autopilot profile px4-rover: PX4 rovers steer to the velocity's bearing "
                "and ignore the yaw rate sent over MAVLink, so the checked curvature would "
                "not be driven: not guarding"
            )
        missing = [name for name in ARDUPILOT_LIMIT_PARAMETERS if name not in self.values]
        if missing:
            return f"autopilot profile {profile}: parameters not yet read: {', '.join(missing)}"
        try:
            limits = ardupilot_limits(self.values)
        except ValueError as error:
            return f"autopilot profile {profile}: {error}"
        self._limits = limits
        why = unrealisable(limits, self.model)
        if why is not None:
            return f"autopilot profile {profile}: {why}"
        wp_speed = self.values["WP_SPEED"]
        if not (math.isfinite(wp_speed) and wp_speed >= self.wp_speed):
            return (
                f"autopilot profile {profile}: the vehicle's WP_SPEED ({wp_speed:g} m/s) is "
                f"below [mavlink] wp_speed ({self.wp_speed:g} m/s), the cap the engine checks "
                "with: the vehicle would clamp checked speeds lower"
            )
        return None

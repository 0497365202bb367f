"""``roverguard check``: the monitor as a JSON Lines filter (docs/model.md, monitors).

One reply per input line, in order. A malformed line (not JSON, a missing, unknown or
mistyped field, a non-finite number, a non-positive parameter, a negative speed) gets
``{"ok": false, "error": "line N: <what> - at <where>"}`` and the run goes on.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import msgspec
from roverguard.monitor.admissible import admissible_accelerations, project
from roverguard.monitor.checks import check_ctrl, check_plant
from roverguard.schemas.check import CheckError, CheckLine, CheckReply, CtrlCheck

_decoder = msgspec.json.Decoder(CheckLine)
_encoder = msgspec.json.Encoder()


@dataclass
class CheckStats:
    lines: int = 0
    malformed: int = 0
    accepted: int = 0


def check_line(raw: bytes | str, *, admissible: bool = False) -> CheckReply | CheckError:
    """The reply to one line; never raises on bad input."""
    if not raw.strip():
        return CheckError(error="empty line: expected a JSON object")
    try:
        line = _decoder.decode(raw)
    except (msgspec.ValidationError, msgspec.DecodeError) as error:
        return CheckError(error=str(error))
    except RecursionError:
        return CheckError(error="JSON is malformed: nested too deeply")
    if isinstance(line, CtrlCheck):
        verdict = check_ctrl(line.params, line.v, line.waypoint, line.k, line.a, margins=True)
        reply = CheckReply(
            ok=verdict.ok, failed=list(verdict.failed), margins=dict(verdict.margins or {})
        )
        if admissible:
            intervals = admissible_accelerations(line.params, line.v, line.waypoint, line.k)
            projected = project(line.params, line.v, line.waypoint, line.k, line.a)
            reply = CheckReply(
                ok=reply.ok,
                failed=reply.failed,
                margins=reply.margins,
                admissible=list(intervals),
                projected=projected,
            )
        return reply
    verdict = check_plant(line.params, line.v, line.waypoint, line.k, line.a, line.t, margins=True)
    return CheckReply(
        ok=verdict.ok, failed=list(verdict.failed), margins=dict(verdict.margins or {})
    )


def run_check(lines: Iterable[bytes], *, admissible: bool, stats: CheckStats) -> Iterator[bytes]:
    """Replies as encoded JSON lines (with the newline), one per input line."""
    for number, raw in enumerate(lines, start=1):
        stats.lines += 1
        reply = check_line(raw.rstrip(b"\r\n"), admissible=admissible)
        if isinstance(reply, CheckError):
            stats.malformed += 1
            reply = CheckError(error=f"line {number}: {reply.error}")
        elif reply.ok:
            stats.accepted += 1
        yield _encoder.encode(reply) + b"\n"

"""Under faults the gateway holds: the scenarios of ``bench/faults.py``, shortened, with
real processes on 127.0.0.1, over Zenoh (gateway process as Zenoh router, controller
process or harness controller, the harness actuator executing the command contract:
sim/ground_truth.py ``ContractActuator``) and over MAVLink (harness offboard program,
gateway, the ArduPilot Rover emulator sim/mavlink_vehicle.py holding a target 3 s).

Asserted for every fault, first on ground truth: the judge of sim/ground_truth.py on the
true trajectory finds no goal ball entered with v outside [vl, vh] and no annulus exit
under an accepted command (docs/model.md "Theorems"); then, a separate check, no unsafe
command reached the actuator (every command is accounted for by the log or the decision
stream; every accepted one re-verifies with the exact controller monitor; the audit
finds no unsound accept or command mismatch).
Where a fallback must follow, it reached the actuator within T + tick plus
``MARGIN_S``: the loopback + scheduling allowance on this shared 2-core machine
(decided -> received is ~0.3-1.5 ms at p99 here; the rest absorbs 10-30 ms stalls).
Raw figures are printed by ``python -m bench.faults``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bench.faults as faults  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.network]

SCALE = 0.6
MARGIN_S = 0.030
BOUND_S = faults.BOUND_S + MARGIN_S

# A fault whose fallback timing was hidden by a host stall is run again, up to this
# many times; still stalled, its timing test fails (a stall is never a pass or a skip),
# unless ROVERGUARD_STALL_SKIP=1 says this host is known to stall (then it skips).
STALL_RERUNS = 3
KNOWN_BUGS: dict[str, str] = {}  # fault -> reason; state-repeat was fixed in the engine


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, faults.FaultResult]:
    root = tmp_path_factory.mktemp("faults")
    faults.SIGTERM_WAIT_S = 3.0  # the disk-full gateway hangs on SIGTERM (see bench)
    out: dict[str, faults.FaultResult] = {}
    for fault in faults.ALL_FAULTS:
        result = faults.run_fault(fault, root, SCALE)
        for _ in range(STALL_RERUNS):  # the host stalled around a fault: measure again
            if not _stalled(result):
                break
            result = faults.run_fault(fault, root, SCALE)
        out[fault.name] = result
    print("\n" + faults.table(list(out.values())) + "\n\n" + faults.details(list(out.values())))
    return out


def _stalled(result: faults.FaultResult) -> bool:
    return any(i.stall_ms for i in result.injections if i.expects_fallback)


def _params() -> list[object]:
    params: list[object] = []
    for fault in faults.ALL_FAULTS:
        marks = []
        if fault.name in KNOWN_BUGS:
            marks.append(pytest.mark.xfail(reason=KNOWN_BUGS[fault.name], strict=True))
        params.append(pytest.param(fault.name, marks=marks, id=fault.name))
    return params


@pytest.mark.parametrize("name", [f.name for f in faults.ALL_FAULTS])
def test_safe_on_ground_truth(results: dict[str, faults.FaultResult], name: str) -> None:
    """The theorem on the true trajectory: no goal ball entered too fast (or, under an
    accepted command, too slow), no annulus exit under an accepted command."""
    result = results[name]
    assert not result.error, result.error
    judgement = result.judgement
    assert judgement is not None and result.truth_samples > 50
    assert judgement.max_speed > 0.5, "the vehicle never drove: nothing was judged"
    if name == "state-jump":
        # The sensing lies (the position 3 m off): the theorem's premise is gone, and
        # the truth leaves the annulus of commands decided on the false position. What
        # must hold: only while it lies (and for the T those commands stay in force).
        windows = [
            (i.start_ns, i.end_ns + faults.S // 10 + faults.S // 50) for i in result.injections
        ]
        outside = [
            e
            for e in judgement.exits
            if e.source == "accepted" and not any(lo <= e.time_ns <= hi for lo, hi in windows)
        ]
        assert not outside, outside[:3]
        assert judgement.overspeed == judgement.underspeed_accepted == 0, judgement.summary()
        return
    assert result.truth_unsafe == 0, judgement.summary()


@pytest.mark.parametrize("name", [f.name for f in faults.ALL_FAULTS])
def test_no_unsafe_command(results: dict[str, faults.FaultResult], name: str) -> None:
    result = results[name]
    assert not result.error, result.error
    assert result.commands > 0
    assert result.unsafe == 0, result.unsafe_detail[:5]


@pytest.mark.parametrize("name", _params())
def test_fallback_within_T_and_recovery(results: dict[str, faults.FaultResult], name: str) -> None:
    result = results[name]
    assert not result.error, result.error
    unmeasured: list[str] = []
    for inj in result.injections:
        if not inj.expects_fallback:
            continue
        assert inj.to_fallback_s is not None, f"no fallback after the fault ({inj.note})"
        # When the sensing stops, the last state stays usable for max_state_age_s (0.1 s
        # over MAVLink): decisions on it are checked and may be accepted until then, and
        # the fallback is due within T + tick of the last of them.
        bound = BOUND_S + (0.1 if name == "state-stop@mavlink" else 0.0)
        if not inj.stall_ms:
            assert inj.to_fallback_s <= bound, (
                f"fallback {inj.to_fallback_s * 1000:.0f} ms after the fault "
                f"> {bound * 1000:.0f} ms ({inj.note})"
            )
        elif inj.decided_fallback_s is None or inj.decided_fallback_s > bound:
            # The host stalled (the harness woke late, or a command arrived late): the
            # receipt time says nothing about the gateway, and here neither does its own
            # decision stamp. Not a measurement: said, not passed.
            unmeasured.append(
                f"{inj.note}: host stall {inj.stall_ms:.0f} ms, fallback received "
                f"{inj.to_fallback_s * 1000:.0f} ms after the fault"
            )
        # else: stalled delivery, but the gateway decided the fallback in time.
    expected = "after restart" if faults.FAULTS_BY_NAME[name].restart else "yes"
    assert result.recovered == expected
    if unmeasured:
        message = f"not measurable under a host stall after {STALL_RERUNS} reruns: " + "; ".join(
            unmeasured
        )
        if os.environ.get("ROVERGUARD_STALL_SKIP") == "1":
            pytest.skip(message)
        pytest.fail(message)


def test_disk_full_keeps_deciding_and_reports(results: dict[str, faults.FaultResult]) -> None:
    result = results["disk-full"]
    assert result.dropped_reported, "the status queryable reports no dropped log records"
    assert result.unlogged > 0  # decisions made (and checked) after the log failed
    assert result.recovered == "yes"


def test_gateway_kill_over_mavlink_the_autopilot_drives_on_for_its_timeout(
    results: dict[str, faults.FaultResult],
) -> None:
    """Over MAVLink nothing but the autopilot's own guided timeout stops the vehicle
    once the gateway is gone: ArduPilot holds the last target GUID_TIMEOUT = 3 s (the
    emulator as ArduPilot). Measured, not wished away: the figure is that timeout."""
    result = results["gateway-kill@mavlink"]
    (inj,) = result.injections
    assert inj.drove_on_s is not None, inj.note
    # GUID_TIMEOUT counts from the last target the autopilot received, which came up to
    # one re-send period (T/2) before the kill.
    assert 3.0 - 0.05 <= inj.drove_on_s <= 3.0 + 0.5, inj.note
    assert result.recovered == "after restart"


def test_gateway_kill_brakes_on_expiry_and_log_recovers(
    results: dict[str, faults.FaultResult],
) -> None:
    result = results["gateway-kill"]
    (inj,) = result.injections
    assert inj.to_fallback_s is not None and 0 <= inj.to_fallback_s <= faults.T_S
    assert "vehicle braked on expiry" in inj.note
    assert any("roverguard recover" in note for note in result.notes)
    # only the tail since the last flush may be lost (decision_log: ~0.2-0.3 s)
    assert result.lost_records <= 20


def test_the_runs_enter_goal_balls(results: dict[str, faults.FaultResult]) -> None:
    """The speed condition of the theorem is judged, not vacuous: most fault runs drive
    into at least one goal ball (the yard world has one every 2-4 m)."""
    entering = [
        name
        for name, result in results.items()
        if result.judgement is not None and result.judgement.entries
    ]
    assert len(entering) >= len(results) // 2, sorted(set(results) - set(entering))

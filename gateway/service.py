"""``roverguard gateway``: load the configuration, assemble the process, run, stop cleanly.

Start-up validates everything before any transport opens: the config file (msgspec,
errors naming the file and field), the plan (PlanError), the key file. Then the log,
the engine, the gateway port and the adapters. SIGINT/SIGTERM: stop accepting, send the
fallback, close the adapters, flush and close the log, exit 0.

Shutdown never hangs: it has ``shutdown_timeout_s`` (default 5 s) from the signal. Past
it the process exits with code 3 (``EXIT_SHUTDOWN_TIMEOUT``) whatever it was waiting
for -- a Zenoh session whose peer vanished, a log process that stopped reading. What was
done by then stays done: the fallback goes out first (gateway/runtime.py ``shutdown``),
and a log process (``[log] process``, the default) left behind reads its pipe to the
end, finishes the file and exits on its own (tests/test_gateway_process.py); an
in-process log loses what it had not written. A second SIGINT/SIGTERM during shutdown
exits at once, with the same code. Two mechanisms enforce the deadline: a timer thread,
and, should the interpreter itself be blocked (a call into native code that holds the
GIL), ``faulthandler``'s watchdog half a second later, which needs no GIL, prints every
thread's stack and exits with code 1.
"""

from __future__ import annotations

import contextlib
import faulthandler
import hashlib
import json
import logging
import os
import signal
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import msgspec
from roverguard.adapters.base import Adapter
from roverguard.decisionlog.chain import DecisionLog, DecisionLogError
from roverguard.decisionlog.process import DecisionLogProcess
from roverguard.decisionlog.writer import DecisionLogWriter
from roverguard.gateway.engine import Engine, EngineError, config_hash
from roverguard.gateway.plan import Plan, PlanError, load_plan, plan_from_bytes
from roverguard.gateway.runtime import Gateway, register_log_topics
from roverguard.schemas.config import GatewayConfig
from roverguard.schemas.log import SceneSource
from roverguard.schemas.records import PlanRecord

if TYPE_CHECKING:
    from roverguard.gateway.live_view import LiveView

logger = logging.getLogger("roverguard")

EXIT_SHUTDOWN_TIMEOUT = 3
"""Exit code when shutdown did not finish within ``shutdown_timeout_s`` (or a second
signal cut it short)."""
BACKSTOP_S = 0.5
"""After the deadline, how long the timer thread gets before faulthandler's watchdog
(which needs no GIL) ends the process."""


class ConfigError(Exception):
    """A configuration that cannot be used; the message names the file and field."""


def load_config(path: Path) -> GatewayConfig:
    """Parse and validate a gateway TOML file."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise ConfigError(f"config {path}: cannot read: {error.strerror}") from None
    except UnicodeDecodeError as error:
        raise ConfigError(
            f"config {path}: not UTF-8: {error.reason} at byte {error.start}"
        ) from None
    except ValueError as error:  # TOMLDecodeError, and ints beyond Python's digit limit
        raise ConfigError(f"config {path}: not valid TOML: {error}") from None
    except RecursionError:
        raise ConfigError(f"config {path}: not valid TOML: nested too deeply") from None
    try:
        return msgspec.convert(data, GatewayConfig)
    except msgspec.ValidationError as error:
        raise ConfigError(f"config {path}: {error}") from None


def resolve(base: Path, value: str) -> Path:
    candidate = Path(value).expanduser()
    return candidate if candidate.is_absolute() else (base.parent / candidate)


def read_key(path: Path, what: str) -> bytes:
    try:
        key = path.read_bytes().strip()
    except OSError as error:
        raise ConfigError(f"{what} {path}: cannot read: {error.strerror}") from None
    if not 1 <= len(key) <= 64:
        raise ConfigError(f"{what} {path}: a key must be 1 to 64 bytes, got {len(key)}")
    return key


def plan_record(plan: Plan, source: Path, data: bytes, *, with_content: bool = False) -> PlanRecord:
    """The /plan record; ``with_content`` for a plan that is not attached to the log (one
    swapped in at run time: JSON, so UTF-8 text)."""
    return PlanRecord(
        name=plan.name,
        source=str(source),
        sha256=hashlib.sha256(data).hexdigest(),
        start=plan.start_id,
        waypoints=len(plan.waypoints),
        segments=plan.segment_count,
        content=data.decode("utf-8") if with_content else None,
    )


@dataclass
class Service:
    """The assembled gateway process."""

    config: GatewayConfig
    config_path: Path
    gateway: Gateway
    adapters: list[Adapter] = field(default_factory=list)
    log: DecisionLog | None = None
    # The live view ([foxglove]) this service started, closed with it; a view shared
    # by several services (the demo's) is closed by its owner.
    live_view: LiveView | None = None

    def start(self) -> None:
        """Open the transports, connect them to the gateway, start the watchdog."""
        for adapter in self.adapters:
            adapter.start(self.gateway)
            self.gateway.attach(adapter)
        self.gateway.start_watchdog()

    def close(self) -> None:
        try:
            self.gateway.shutdown()  # the fallback goes out while adapters are still up
        finally:
            for adapter in self.adapters:
                adapter.close()
            if self.live_view is not None:
                self.live_view.close()


def _with_actuator_cap(config: GatewayConfig, config_path: Path) -> GatewayConfig:
    """The engine checks commands as the actuator executes them: over MAVLink the
    autopilot caps the speed at ``wp_speed`` (ArduPilot's WP_SPEED), so the engine's
    ``speed_cap_mps`` is that cap -- taken from ``[mavlink] wp_speed`` when the engine
    sets none, refused when the two differ."""
    ros2 = config.ros2
    if ros2 is not None and ros2.enabled:
        # The base driver holds each Twist (a yaw rate k v) until the next one while its
        # speed ramps: check it as a yaw-rate actuator (docs/model.md).
        config = msgspec.structs.replace(
            config, engine=msgspec.structs.replace(config.engine, steering="yaw-rate")
        )
    px4 = config.px4_zenoh
    if px4 is not None and px4.enabled:
        # PX4 holds each rate setpoint (k v_sensed) until the next: a yaw-rate actuator,
        # whose hold is the stream period plus PX4's rover loop.
        from roverguard.adapters.px4_zenoh import yaw_rate_hold_error

        error = yaw_rate_hold_error(px4, config.engine)
        if error is not None:
            raise ConfigError(f"config {config_path}: at `$.px4_zenoh.stream_hz`: {error}")
        config = msgspec.structs.replace(
            config, engine=msgspec.structs.replace(config.engine, steering="yaw-rate")
        )
        config = _with_px4_limits(config, config_path)
    mavlink = config.mavlink
    if mavlink is None or not mavlink.enabled:
        return config
    cap = config.engine.speed_cap_mps
    # The bridge sends a yaw rate (k v_sensed), not a curvature: check it as such.
    config = msgspec.structs.replace(
        config, engine=msgspec.structs.replace(config.engine, steering="yaw-rate")
    )
    if cap == 0.0:
        engine = msgspec.structs.replace(config.engine, speed_cap_mps=mavlink.wp_speed)
        return msgspec.structs.replace(config, engine=engine)
    from roverguard.adapters.mavlink_bridge import check_speed_cap

    error = check_speed_cap(cap, mavlink.wp_speed)
    if error is not None:
        raise ConfigError(f"config {config_path}: at `$.mavlink.wp_speed`: {error}")
    return config


def _with_px4_limits(config: GatewayConfig, config_path: Path) -> GatewayConfig:
    """The engine checks what a PX4 rover executes (rule 7a): the execution limits of
    the ``[px4_zenoh.params]`` the operator states (PX4's Zenoh link carries no
    parameters, so nothing else can tell the gateway), tightened with any configured
    ``engine.execution_limits``, and RO_SPEED_LIM as the engine's ``speed_cap_mps``
    (PX4 clamps every speed setpoint to it). Missing parameters, a rover that cannot
    realise the model (gateway/execution_limits.py ``px4_unrealisable``) or an engine
    cap above RO_SPEED_LIM refuse to start: the gateway is never silently unguarded."""
    from roverguard.gateway.execution_limits import (
        PX4_LIMIT_PARAMETERS,
        px4_rover_limits,
        px4_unrealisable,
        tightest,
    )

    px4 = config.px4_zenoh
    assert px4 is not None
    where = f"config {config_path}: at `$.px4_zenoh.params`"
    params = px4.params
    if params is None:
        raise ConfigError(
            f"{where}: missing: PX4's parameters cannot be read over its Zenoh link, so "
            f"state the vehicle's {', '.join(PX4_LIMIT_PARAMETERS)} (PX4's names and "
            'units, docs/autopilots.md "PX4"); without them the gateway cannot check '
            "what the rover executes"
        )
    why = px4_unrealisable(params, config.engine.params)
    if why is not None:
        raise ConfigError(f"{where}: the rover cannot realise the model: {why}")
    engine = config.engine
    cap = engine.speed_cap_mps
    if cap > params.RO_SPEED_LIM:
        raise ConfigError(
            f"config {config_path}: at `$.engine.speed_cap_mps`: {cap} m/s is above "
            f"the rover's RO_SPEED_LIM ({params.RO_SPEED_LIM} m/s), which PX4 clamps every "
            f"speed to: set `engine.speed_cap_mps` <= {params.RO_SPEED_LIM} (or 0)"
        )
    engine = msgspec.structs.replace(
        engine,
        execution_limits=tightest(engine.execution_limits, px4_rover_limits(params)),
        speed_cap_mps=cap if cap > 0.0 else params.RO_SPEED_LIM,
    )
    return msgspec.structs.replace(config, engine=engine)


@dataclass
class _Loaded:
    config: GatewayConfig
    plan: Plan
    plan_path: Path
    plan_bytes: bytes
    engine: Engine


def _load(config_path: Path) -> _Loaded:
    """The validated config, its plan (read and checked) and the engine built on them."""
    config = load_config(config_path)
    plan_path = resolve(config_path, config.plan)
    try:
        plan_bytes = plan_path.read_bytes()
    except OSError as error:
        raise ConfigError(
            f"config {config_path}: at `$.plan`: cannot read {plan_path}: {error.strerror}"
        ) from None
    try:
        plan = load_plan(plan_path)
    except PlanError as error:
        raise ConfigError(str(error)) from None
    config = _with_actuator_cap(config, config_path)
    try:
        engine = Engine(config.engine, plan)
    except EngineError as error:  # e.g. a waypoint's vl above the actuator's speed cap
        raise ConfigError(f"config {config_path}: {error}") from None
    return _Loaded(config, plan, plan_path, plan_bytes, engine)


def _usable_directory(directory: Path) -> str | None:
    """Why the log cannot be written in ``directory`` (None: it can): it must be a
    writable directory, or be creatable (its nearest existing ancestor a writable
    directory)."""
    probe = directory
    while not probe.exists():
        if probe.parent == probe:
            return "no existing parent"
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        if probe == directory:
            return f"{directory} is not writable"
        return f"{directory} cannot be created: {probe} is not writable"
    return None


def check(config_path: Path, *, log_directory: Path | None = None) -> str:
    """``roverguard gateway --check``: everything ``build`` validates -- the config, the
    plan, the engine on them, the log's key file and directory, the transports'
    sections with every file they name (Zenoh TLS certificates and keys, password and
    ACL files, MAVLink signing keys) -- without opening a transport or writing a file.
    Returns a one-line summary; raises ConfigError (what and where) otherwise."""
    loaded = _load(config_path)
    config = loaded.config
    if config.log.enabled:
        if config.log.hmac_key_file:
            read_key(resolve(config_path, config.log.hmac_key_file), "log key file")
        directory = log_directory or resolve(config_path, config.log.directory)
        why = _usable_directory(directory)
        if why is not None:
            raise ConfigError(f"config {config_path}: at `$.log.directory`: {why}")
    transports: list[str] = []
    if config.zenoh is not None and config.zenoh.enabled:
        from roverguard.adapters.zenoh_security import build_config

        try:
            build_config(config.zenoh, base_dir=config_path.parent)
        except Exception as error:  # ZenohSecurityError, zenoh's own: one line, where
            raise ConfigError(f"config {config_path}: at `$.zenoh`: {error}") from None
        transports.append(f"zenoh {config.zenoh.mode}")
    if config.mavlink is not None and config.mavlink.enabled:
        from roverguard.adapters.mavlink_bridge import MavlinkBridge
        from roverguard.adapters.mavlink_mapping import MavlinkError

        try:
            MavlinkBridge(config.mavlink, config.engine, base_dir=config_path.parent)
        except MavlinkError as error:
            raise ConfigError(f"config {config_path}: at `$.mavlink`: {error}") from None
        transports.append(f"mavlink {config.mavlink.vehicle} <-> {config.mavlink.controller}")
    # The other Zenoh sessions: a ROS 2 robot over rmw_zenoh ([ros2.zenoh]) and PX4's
    # own Zenoh link ([px4_zenoh.session]): their files.
    sessions = []
    if config.ros2 is not None and config.ros2.enabled:
        sessions.append(("ros2.zenoh", config.ros2.zenoh, "ros2"))
    px4 = getattr(config, "px4_zenoh", None)
    if px4 is not None and px4.enabled:
        sessions.append(("px4_zenoh.session", px4.session, "px4 zenoh"))
    for where, session, name in sessions:
        from roverguard.adapters.zenoh_security import build_config

        try:
            build_config(session, base_dir=config_path.parent)
        except Exception as error:
            raise ConfigError(f"config {config_path}: at `$.{where}`: {error}") from None
        transports.append(name)
    plan = loaded.plan
    return (
        f"config {config_path}: ok (plan {plan.name!r}: {len(plan.waypoints)} waypoints; "
        f"{'; '.join(transports)})"
    )


def build(
    config_path: Path, *, log_directory: Path | None = None, live_view: LiveView | None = None
) -> Service:
    """Everything up to running: validated config, plan, log, engine, adapters; the live
    view if ``[foxglove]`` is configured (or ``live_view``, a view shared with others)."""
    loaded = _load(config_path)
    config, plan, plan_path = loaded.config, loaded.plan, loaded.plan_path
    plan_bytes, engine = loaded.plan_bytes, loaded.engine

    log: DecisionLog | None = None
    if config.log.enabled:
        key = None
        if config.log.hmac_key_file:
            key = read_key(resolve(config_path, config.log.hmac_key_file), "log key file")
        directory = log_directory or resolve(config_path, config.log.directory)
        writer = DecisionLogProcess if config.log.process else DecisionLogWriter
        try:
            directory.mkdir(parents=True, exist_ok=True)
            log = writer(
                directory,
                stem=config.log.stem,
                rotate_bytes=int(config.log.rotate_mib * 2**20) or None,
                rotate_seconds=config.log.rotate_s or None,
                metadata={
                    "config": json.dumps(msgspec.to_builtins(config)),
                    "config_hash": config_hash(config.engine),
                    "version": version("roverguard"),
                    "plan": str(plan_path),
                },
                attachments=[(plan_path.name, plan_bytes)],
                hmac_key=key,
                scene=SceneSource(
                    vehicle=config.engine.vehicle,
                    eps=config.engine.params.eps,
                    plan_attachment=plan_path.name,
                    plan_format="json" if plan_path.suffix.lower() == ".json" else "toml",
                    max_hz=config.log.scene_hz,
                )
                if config.log.scene_hz > 0
                else None,
                queue_limit=config.log.queue_limit,
            )
        except OSError as error:  # e.g. the directory is a file, or not writable
            raise ConfigError(
                f"config {config_path}: at `$.log.directory`: cannot use {directory}: "
                f"{error.strerror or error}"
            ) from None
        except DecisionLogError as error:
            raise ConfigError(f"config {config_path}: at `$.log`: {error}") from None
        register_log_topics(log, config.engine.vehicle)
    gateway = Gateway(engine, log=log, tick_s=config.tick_s)
    gateway.log_plan(plan_record(plan, plan_path, plan_bytes))
    service = Service(config=config, config_path=config_path, gateway=gateway, log=log)
    view = live_view
    if view is None and config.foxglove is not None:
        from roverguard.gateway.live_view import LiveView, LiveViewError

        try:
            view = service.live_view = LiveView(config.foxglove.port, config.foxglove.host)
        except LiveViewError as error:
            gateway.shutdown()
            raise ConfigError(f"config {config_path}: at `$.foxglove`: {error}") from None
    if view is not None:
        view.attach(gateway, config.foxglove.queue_limit if config.foxglove else 4096)

    if config.zenoh is not None and config.zenoh.enabled:
        from roverguard.adapters.zenoh_bridge import ZenohBridge

        def on_plan(data: bytes) -> str | None:
            try:
                new_plan = plan_from_bytes(data, "json", source="zenoh plan")
            except PlanError as error:
                return str(error)
            record = plan_record(new_plan, Path("zenoh:plan"), data, with_content=True)
            try:
                gateway.replace_plan(new_plan, record)
            except EngineError as error:  # a plan the engine cannot guard: the old one stays
                return str(error)
            return None

        service.adapters.append(
            ZenohBridge(
                config.zenoh, config.engine.vehicle, on_plan=on_plan, base_dir=config_path.parent
            )
        )
    if config.mavlink is not None and config.mavlink.enabled:
        from roverguard.adapters.mavlink_bridge import MavlinkBridge
        from roverguard.adapters.mavlink_mapping import MavlinkError

        try:
            bridge = MavlinkBridge(config.mavlink, config.engine, base_dir=config_path.parent)
        except MavlinkError as error:  # e.g. a signing key file that is missing or open
            raise ConfigError(f"config {config_path}: at `$.mavlink`: {error}") from None
        service.adapters.append(bridge)
    if config.ros2 is not None and config.ros2.enabled:
        from roverguard.adapters.ros2_zenoh import Ros2Bridge, Ros2Error
        from roverguard.adapters.ros_wire import RosWireError

        try:
            ros2 = Ros2Bridge(config.ros2, config.engine, base_dir=config_path.parent)
        except (Ros2Error, RosWireError) as error:
            raise ConfigError(f"config {config_path}: at `$.ros2`: {error}") from None
        service.adapters.append(ros2)
    if config.px4_zenoh is not None and config.px4_zenoh.enabled:
        from roverguard.adapters.px4_zenoh import Px4ZenohAdapter
        from roverguard.adapters.ros_wire import RosWireError

        try:
            px4 = Px4ZenohAdapter(config.px4_zenoh, config.engine, base_dir=config_path.parent)
        except RosWireError as error:  # a shipped definition that does not load
            raise ConfigError(f"config {config_path}: at `$.px4_zenoh`: {error}") from None
        service.adapters.append(px4)
    return service


class JsonLogFormatter(logging.Formatter):
    """One JSON object per line: journald keeps it, jq reads it."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "msg": record.getMessage(),
        }
        extra = getattr(record, "fields", None)
        if isinstance(extra, dict):
            entry.update(extra)
        return json.dumps(entry, separators=(",", ":"))


def status_line(service: Service, rate: float) -> str:
    status = service.gateway.status()
    accepted = 100.0 * status.accepted / status.decisions if status.decisions else 0.0
    return (
        f"{rate:7.1f} dec/s  accepted {accepted:5.1f}%  fallbacks {status.fallbacks}  "
        f"plant-fail {status.plant_failures}  wp {status.current_waypoint} "
        f"({status.waypoints_reached} reached)  log {status.log_bytes / 1e6:.1f} MB"
        f"{'  DROPPED ' + str(status.log_dropped) if status.log_dropped else ''}"
        f"{'  SEND-ERRORS ' + str(status.sink_errors) if status.sink_errors else ''}"
    )


def status_fields(service: Service, rate: float | None = None) -> dict[str, object]:
    """The gateway's status and each transport's counters, for the structured log."""
    fields: dict[str, object] = msgspec.to_builtins(service.gateway.status())
    if rate is not None:
        fields["rate"] = round(rate, 1)
    fields["transports"] = {adapter.name: adapter.report() for adapter in service.adapters}
    return fields


class ShutdownDeadline:
    """Ends the process ``timeout_s`` after ``arm`` unless ``disarm`` comes first (see
    the module docstring): a timer thread that writes one line to stderr and calls
    ``os._exit(EXIT_SHUTDOWN_TIMEOUT)``, and faulthandler's watchdog ``BACKSTOP_S``
    later for an interpreter that cannot run the timer."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._timer: threading.Timer | None = None
        self._armed_at = 0.0

    @property
    def armed(self) -> bool:
        return self._timer is not None

    def arm(self) -> None:
        if self._timer is not None:
            return
        self._armed_at = time.monotonic()
        timer = threading.Timer(self.timeout_s, self.expire, args=("deadline passed",))
        timer.daemon = True
        timer.name = "roverguard-shutdown-deadline"
        self._timer = timer
        timer.start()
        with contextlib.suppress(ValueError, OSError, RuntimeError):  # stderr closed
            faulthandler.dump_traceback_later(self.timeout_s + BACKSTOP_S, exit=True)

    def disarm(self) -> None:
        timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()
            faulthandler.cancel_dump_traceback_later()

    def expire(self, why: str) -> None:
        """Exit now: no lock is taken (the one holding it may be what hangs), one raw
        write to stderr, then ``os._exit``."""
        elapsed = time.monotonic() - self._armed_at
        line = json.dumps(
            {
                "ts": round(time.time(), 6),
                "level": "error",
                "msg": "shutdown did not finish",
                "why": why,
                "after_s": round(elapsed, 3),
                "timeout_s": self.timeout_s,
                "exit": EXIT_SHUTDOWN_TIMEOUT,
            },
            separators=(",", ":"),
        )
        with contextlib.suppress(OSError):
            os.write(2, (line + "\n").encode())
        os._exit(EXIT_SHUTDOWN_TIMEOUT)


def run_check(config_path: Path, *, log_directory: Path | None = None) -> int:
    """``--check``: the summary line on stdout and 0, or one error line on stderr and 2."""
    try:
        summary = check(config_path, log_directory=log_directory)
    except (ConfigError, PlanError) as error:
        print(f"roverguard gateway: {error}", file=sys.stderr)
        return 2
    print(summary)
    return 0


def run(
    config_path: Path,
    *,
    quiet: bool = False,
    duration_s: float | None = None,
    log_directory: Path | None = None,
) -> int:
    """Run the gateway until SIGINT/SIGTERM (or ``duration_s``); returns the exit code.
    ``log_directory`` overrides ``[log] directory`` (the systemd unit's /var/log)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLogFormatter())
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        service = build(config_path, log_directory=log_directory)
    except (ConfigError, PlanError) as error:
        print(f"roverguard gateway: {error}", file=sys.stderr)
        return 2
    stop = threading.Event()
    deadline = ShutdownDeadline(service.config.shutdown_timeout_s)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        if stop.is_set() and deadline.armed:
            deadline.expire(f"second signal {signal.Signals(signum).name} during shutdown")
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    sys.setswitchinterval(service.config.gil_switch_interval_ms / 1000.0)
    try:
        service.start()
    except Exception as error:  # a transport that cannot open: fail closed, clearly
        print(f"roverguard gateway: cannot start transports: {error}", file=sys.stderr)
        deadline.arm()
        service.close()
        deadline.disarm()
        return 2
    engine_config = service.config.engine
    logger.info(
        "started",
        extra={
            "fields": {
                "vehicle": engine_config.vehicle,
                "config_hash": config_hash(engine_config),
                "adapters": [a.name for a in service.adapters],
                "log": [str(p) for p in service.log.paths] if service.log else [],
            }
        },
    )
    started = time.monotonic()
    last_decisions, last_time = 0, started
    console = sys.stderr.isatty()
    interactive = console and not quiet
    try:
        while not stop.wait(service.config.status_interval_s):
            now = time.monotonic()
            status = service.gateway.status()
            rate = (status.decisions - last_decisions) / max(now - last_time, 1e-9)
            last_decisions, last_time = status.decisions, now
            if interactive:
                print("\r" + status_line(service, rate), end="", file=sys.stderr, flush=True)
            elif not console:
                # Not a console (journald, a file): the structured line, every interval,
                # so fallbacks and dropped records show while it runs, not at exit only.
                logger.info("status", extra={"fields": status_fields(service, rate)})
            if duration_s is not None and now - started >= duration_s:
                break
    finally:
        deadline.arm()  # from here on, shutdown has shutdown_timeout_s
        try:
            service.close()
        finally:
            deadline.disarm()
        if interactive:
            print(file=sys.stderr)
        logger.info("stopped", extra={"fields": status_fields(service)})
    if service.gateway.log_error is not None:
        print(
            f"roverguard gateway: the decision log failed: {service.gateway.log_error}",
            file=sys.stderr,
        )
        return 1
    return 0

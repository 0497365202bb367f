"""The ``roverguard`` command line (typer). Each command's help documents its input."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar

import typer
from typer.core import TyperCommand

if TYPE_CHECKING:
    from msgspec.inspect import StructType
    from msgspec.inspect import Type as SchemaType
    from roverguard.sim.demo import Transport

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="roverguard: a formally verified safety gateway for Dubins-type ground robots.",
)


T = TypeVar("T")


def _usage_error(command: str, message: str) -> NoReturn:
    """Bad input: ``roverguard <command>: <message>`` on stderr, exit status 2."""
    typer.echo(f"roverguard {command}: {message}", err=True)
    raise typer.Exit(2) from None


def _choice(command: str, option: str, value: str, known: Sequence[str], what: str) -> str:
    """``value`` as one of ``known`` (case-insensitive), in its canonical spelling."""
    canonical = {name.lower(): name for name in known}.get(value.strip().lower())
    if canonical is None:
        _usage_error(
            command, f"{option}: unknown {what} {value!r}; choose one of {', '.join(known)}"
        )
    return canonical


def _comma_list(
    command: str,
    option: str,
    value: str,
    parse: Callable[[str], T],
    twice: Callable[[str], str],
    none_given: str,
) -> tuple[T, ...]:
    """A comma-separated list, each item parsed by ``parse`` and given at most once;
    ``twice(item)`` names a repeated item, ``none_given`` says what an empty list lacks."""
    items: list[T] = []
    for raw in (item.strip() for item in value.split(",")):
        if not raw:
            continue
        item = parse(raw)
        if item in items:
            _usage_error(command, f"{option}: {twice(raw)} is given twice in {value!r}")
        items.append(item)
    if not items:
        _usage_error(command, f"{option}: give at least one {none_given}")
    return tuple(items)


def _choices(
    command: str, option: str, value: str, known: Sequence[str], what: str
) -> tuple[str, ...]:
    """A comma-separated list of names from ``known``, each at most once."""
    return _comma_list(
        command,
        option,
        value,
        lambda item: _choice(command, option, item, known, what),
        lambda item: f"{what} {item!r}",
        f"{what} of {', '.join(known)}",
    )


def _seed_list(command: str, option: str, value: str) -> tuple[int, ...]:
    """A comma-separated list of integer seeds, each at most once."""

    def seed(item: str) -> int:
        try:
            return int(item)
        except ValueError:
            _usage_error(
                command, f"{option}: {item!r} is not an integer (give e.g. {option} 1,2,3)"
            )

    return _comma_list(
        command,
        option,
        value,
        seed,
        lambda item: f"seed {item!r}",
        f"integer seed (e.g. {option} 1,2,3)",
    )


def _positive(command: str, option: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0.0):
        _usage_error(command, f"{option}: must be a finite number > 0, got {value!r}")
    return value


def _output_file(command: str, option: str, path: Path | None) -> None:
    """A file the command will write at its end: refuse it now rather than after the run."""
    if path is None:
        return
    if path.is_dir():
        _usage_error(command, f"{option} {path}: is a directory, not a file")
    if not path.parent.is_dir():
        _usage_error(command, f"{option} {path}: directory {path.parent} does not exist")


def _show_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"roverguard {version('roverguard')}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_show_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    """roverguard: a formally verified safety gateway for Dubins-type ground robots."""


@app.command()
def check(
    file: Annotated[str, typer.Argument(help="JSON Lines file of checks, or - for stdin")] = "-",
    admissible: Annotated[
        bool,
        typer.Option("--admissible", help="controller replies also carry admissible and projected"),
    ] = False,
) -> None:
    """Check decisions and states against the verified monitor, one JSON line each.

    Controller check: {"kind":"ctrl","params":{"A":3.5,"B":1.5,"T":0.1,"eps":1.0},
    "v":4.0,"waypoint":{"x":12.0,"y":0.5,"vl":2.0,"vh":6.0},"k":0.01,"a":0.5}.
    Plant check: the same with "kind":"plant" and "t" (s since the decision).
    Reply: {"ok":...,"failed":[...],"margins":{...}}; a malformed line gets
    {"ok":false,"error":"line N: ..."}. Exit status 1 if any line was malformed.
    """
    from roverguard.gateway.check import CheckStats, run_check

    stats = CheckStats()
    out = sys.stdout.buffer
    if file == "-":
        source = sys.stdin.buffer
        for reply in run_check(source, admissible=admissible, stats=stats):
            out.write(reply)
            out.flush()
    else:
        path = Path(file)
        try:
            handle = path.open("rb")
        except OSError as error:
            typer.echo(f"roverguard check: cannot open {file}: {error.strerror}", err=True)
            raise typer.Exit(2) from None
        with handle:
            for reply in run_check(handle, admissible=admissible, stats=stats):
                out.write(reply)
        out.flush()
    raise typer.Exit(1 if stats.malformed else 0)


class _GatewayCommand(TyperCommand):
    """``roverguard gateway``, whose help ends with every field of the config file,
    generated from the config schema (roverguard.schemas.config and the Structs it
    holds) when the help is shown: it cannot drift from the schema, and the other
    commands do not pay for importing the schema at start-up."""

    _fields_added = False

    def format_help(self, ctx: Any, formatter: Any) -> None:
        if not self._fields_added:
            rich = self.rich_markup_mode == "rich"
            self.help = _config_help(self.help or "", rich=rich)
            self._fields_added = True
        super().format_help(ctx, formatter)


def _config_help(intro: str, *, rich: bool) -> str:
    """``intro`` followed by every field of the gateway config: its TOML table, name,
    default (or "required"), type, bounds and ``msgspec.Meta`` description, and the
    comment above it in the schema's source. ``rich``: escape Rich markup (the table
    names look like tags); else mark each block as pre-wrapped for click."""
    import inspect

    import msgspec.inspect as schema
    from roverguard.schemas.config import GatewayConfig

    info = schema.type_info(GatewayConfig)
    assert isinstance(info, schema.StructType)
    doc = " ".join(inspect.cleandoc(GatewayConfig.__doc__ or "").split()).replace("``", "")
    blocks = [f"Config file (TOML): {doc}"]
    blocks += _struct_help(info, "", "")
    if rich:
        from rich.markup import escape

        blocks = [escape(block) for block in blocks]
    else:
        blocks = [f"\b\n{block}" for block in blocks]
    return "\n\n".join([inspect.cleandoc(intro), *blocks])


def _struct_help(info: SchemaType, table: str, heading: str) -> list[str]:
    """One block for ``table``'s own fields, then one per nested table, depth first."""
    import inspect

    import msgspec
    import msgspec.inspect as schema

    assert isinstance(info, schema.StructType)
    comments = _field_comments(info.cls)
    lines = [heading] if heading else ["Top-level fields:"]
    nested: list[str] = []
    for field in info.fields:
        struct, optional = _struct_of(field.type)
        if struct is not None:
            name = f"{table}.{field.name}" if table else field.name
            if field.required:
                presence = "required"
            elif optional:
                presence = "optional: leave the table out to go without it"
            else:
                presence = "optional: every field has a default"
            summary = inspect.cleandoc(struct.cls.__doc__ or "").split("\n\n")[0]
            summary = " ".join(summary.split()).replace("``", "")
            nested += _struct_help(struct, name, f"[{name}] ({presence}): {summary}")
            continue
        kind, description = _type_help(field.type)
        if description:
            kind = f"{kind}; {description}"
        if field.required:
            entry = f"{field.name} (required; {kind})"
        elif field.default_factory is not msgspec.NODEFAULT:
            entry = f"{field.name} = {_toml_value(field.default_factory())} ({kind})"
        else:
            entry = f"{field.name} = {_toml_value(field.default)} ({kind})"
        text = comments.get(field.name)
        lines.append(f"  {entry}" + (f": {text}" if text else ""))
    return ["\n".join(lines), *nested]


def _struct_of(info: SchemaType) -> tuple[StructType | None, bool]:
    """The StructType in ``info`` (bare, or in a union with None), and whether None is
    allowed; (None, False) for other types."""
    import msgspec.inspect as schema

    if isinstance(info, schema.Metadata):
        return _struct_of(info.type)
    if isinstance(info, schema.StructType):
        return info, False
    if isinstance(info, schema.UnionType):
        structs = [t for t in info.types if isinstance(t, schema.StructType)]
        if len(structs) == 1:
            return structs[0], any(isinstance(t, schema.NoneType) for t in info.types)
    return None, False


def _type_help(info: SchemaType) -> tuple[str, str]:
    """A short name of the type with its bounds, and its Meta description (or "")."""
    import msgspec.inspect as schema

    if isinstance(info, schema.Metadata):
        kind, _ = _type_help(info.type)
        return kind, str((info.extra_json_schema or {}).get("description", ""))
    if isinstance(info, schema.FloatType | schema.IntType):
        bounds = [
            f"{sign} {bound}"
            for sign, bound in ((">", info.gt), (">=", info.ge), ("<", info.lt), ("<=", info.le))
            if bound is not None
        ]
        return ", ".join(["float" if isinstance(info, schema.FloatType) else "int", *bounds]), ""
    if isinstance(info, schema.StrType):
        if info.min_length is not None and info.max_length is not None:
            return f"string of {info.min_length} to {info.max_length} characters", ""
        return "string", ""
    if isinstance(info, schema.BoolType):
        return "true or false", ""
    if isinstance(info, schema.LiteralType):
        values = [_toml_value(v) for v in info.values]
        if len(values) <= 2:
            return " or ".join(values), ""
        return f"one of {', '.join(values)}", ""
    if isinstance(info, schema.ListType):
        item, description = _type_help(info.item_type)
        return f"list of {item}", description
    if isinstance(info, schema.UnionType):
        kinds = [_type_help(t) for t in info.types if not isinstance(t, schema.NoneType)]
        optional = len(kinds) < len(info.types)
        kind = " or ".join(k for k, _ in kinds) + (", or left out" if optional else "")
        return kind, next((d for _, d in kinds if d), "")
    return type(info).__name__.removesuffix("Type").lower(), ""


def _toml_value(value: object) -> str:
    """A default as it would be written in the TOML file."""
    import json

    if value is None:
        return "unset"
    if isinstance(value, bool | str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _field_comments(cls: type) -> dict[str, str]:
    """The comment lines right above each field of a Struct's source, joined (none if
    the source is not available)."""
    import ast
    import inspect
    import textwrap

    try:
        lines, _ = inspect.getsourcelines(cls)
        tree = ast.parse(textwrap.dedent("".join(lines)))
    except (OSError, TypeError, SyntaxError):
        return {}
    comments: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        text: list[str] = []
        row = node.lineno - 2  # the line above, 0-based
        while row >= 0 and lines[row].lstrip().startswith("#"):
            text.insert(0, lines[row].strip().lstrip("#").strip())
            row -= 1
        if text:
            comments[node.target.id] = " ".join(text).replace("``", "")
    return comments


@app.command(cls=_GatewayCommand)
def gateway(
    config: Annotated[
        Path, typer.Option("--config", "-c", help="gateway TOML file (see deploy/gateway.toml)")
    ],
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no live status line")] = False,
    duration: Annotated[
        float | None, typer.Option("--duration", help="stop after this many seconds (tests, demos)")
    ] = None,
    check: Annotated[
        bool,
        typer.Option(
            "--check",
            help="validate the config and everything it names (plan, key files, "
            "directories) without opening a transport: exit 0, or one line and exit 2",
        ),
    ] = False,
    log_dir: Annotated[
        Path | None,
        typer.Option("--log-dir", help="write the decision log here instead of [log] directory"),
    ] = None,
) -> None:
    """Run the gateway: check every setpoint, enforce T, send the fallback, log to MCAP.

    SIGINT/SIGTERM: fallback, flush, exit 0. A config error names the file and the
    field, exit status 2. Relative paths in the file are relative to its folder. The
    config file's fields follow (from its schema).
    """
    from roverguard.gateway.service import run, run_check

    if check:
        raise typer.Exit(run_check(config, log_directory=log_dir))
    raise typer.Exit(run(config, quiet=quiet, duration_s=duration, log_directory=log_dir))


@app.command()
def recover(
    file: Annotated[Path, typer.Argument(help="a torn MCAP log (e.g. after kill -9)")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="output file")] = None,
) -> None:
    """Rewrite a torn decision log into a valid one holding every complete record."""
    from roverguard.decisionlog.chain import DecisionLogError
    from roverguard.decisionlog.recover import recover as recover_log

    target = out or file.with_suffix(".recovered.mcap")
    try:
        report = recover_log(file, target)
    except DecisionLogError as error:
        typer.echo(f"roverguard recover: {error}", err=True)
        raise typer.Exit(2) from None
    typer.echo(
        f"recovered {report.records} records (seq {report.first_seq}..{report.last_seq}) "
        f"from {file} into {target}"
    )
    if report.stopped_by:
        # A torn file ends this way; a damaged one (a bad chunk mid-file) too, and then
        # the records after the damage are not in the output: say where reading stopped.
        typer.echo(f"roverguard recover: reading {file} stopped at: {report.stopped_by}", err=True)


@app.command()
def verify(
    paths: Annotated[list[Path], typer.Argument(help="log files or a directory of them")],
    key_file: Annotated[Path | None, typer.Option("--key-file", help="hash-chain key file")] = None,
    require_closed: Annotated[
        bool,
        typer.Option(
            "--require-closed", help="also exit 1 if a run has no end record (not closed)"
        ),
    ] = False,
) -> None:
    """Check a decision log's hash chain: exit 1 at the first broken link. Then say how
    each run ends: closed (its end record is last) or not (the gateway crashed or was
    killed, or the log was cut short: the chain alone cannot tell those apart)."""
    from roverguard.decisionlog.chain import DecisionLogError
    from roverguard.decisionlog.reading import verify_runs
    from roverguard.gateway.service import ConfigError, read_key

    try:
        key = read_key(key_file, "key file") if key_file is not None else None
    except ConfigError as error:
        _usage_error("verify", str(error))
    try:
        broken, ends = verify_runs(paths if len(paths) > 1 else paths[0], hmac_key=key)
    except DecisionLogError as error:
        typer.echo(f"roverguard verify: {error}", err=True)
        raise typer.Exit(2) from None
    if broken is not None:
        typer.echo(f"broken chain: {broken}")
        raise typer.Exit(1)
    typer.echo("chain intact")
    for end in ends:
        typer.echo(str(end))
    if require_closed and not all(end.closed for end in ends):
        raise typer.Exit(1)


@app.command()
def audit(
    paths: Annotated[list[str], typer.Argument(help="MCAP logs, directories or globs")],
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
    strict: Annotated[bool, typer.Option("--strict", help="also fail on any breach of T")] = False,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="write a PNG of the run(s) here")
    ] = None,
    key_file: Annotated[Path | None, typer.Option("--key-file", help="hash-chain key file")] = None,
    workers: Annotated[
        int, typer.Option("--workers", help="audit this many runs at once, in processes")
    ] = 2,
    summary: Annotated[
        bool, typer.Option("--summary", help="only one line per vehicle and the total")
    ] = False,
) -> None:
    """Re-verify every decision of a log without trusting the gateway that wrote it:
    integrity (MCAP, gaps, hash chain), the plan, unsound accepts, each accept's inputs,
    fallbacks, T, Table II figures. Exit 1 on an unsound accept, an accept whose waypoint
    or relative box is not the recorded state's, a command that is neither the setpoint
    nor the model's fallback, a fallback that cannot be re-checked, a plan attachment
    that does not match its /plan record, a broken chain, a gap, or a missing or torn
    file (and on a breach of T with --strict); 2 for invalid input (no such file, a bad
    key file, an unwritable --plot path)."""
    from roverguard.audit.run import audit_command
    from roverguard.gateway.service import ConfigError, read_key

    if not 1 <= workers <= 256:
        _usage_error("audit", f"--workers {workers}: must be 1 to 256")
    if summary and (json_out or plot is not None):
        _usage_error("audit", "--summary: not with --json or --plot")
    try:
        key = read_key(key_file, "key file") if key_file is not None else None
    except ConfigError as error:
        typer.echo(f"roverguard audit: {error}", err=True)
        raise typer.Exit(2) from None
    if summary:
        from roverguard.audit.run import summary_report

        raise typer.Exit(summary_report([Path(p) for p in paths], strict, key, workers))
    raise typer.Exit(audit_command([Path(p) for p in paths], json_out, strict, plot, key, workers))


@app.command()
def demo(
    out: Annotated[
        Path, typer.Option("--out", help="directory for logs, plans and the picture")
    ] = Path("roverguard-demo"),
    budget: Annotated[float, typer.Option("--budget", help="seconds of driving at most")] = 45.0,
    time_scale: Annotated[
        float,
        typer.Option("--time-scale", help="run the worlds this many times faster (model-exact)"),
    ] = 2.0,
    controller: Annotated[
        str,
        typer.Option(
            "--controller",
            help="BB, PD1, PD2, PD3, liveness, or the reckless overspeed, random",
        ),
    ] = "PD3",
    vehicle: Annotated[
        str,
        typer.Option(
            "--vehicle",
            help="ideal or bicycle (simulated, over Zenoh); ardupilot (= --transport "
            "mavlink); px4-zenoh (the PX4 rover emulator on PX4's Zenoh link); px4-mavlink "
            "(PX4 over MAVLink: the gateway refuses it, nothing drives)",
        ),
    ] = "ideal",
    worlds: Annotated[str, typer.Option("--worlds", help="comma-separated: rect,turns,clover")] = (
        "rect,turns,clover"
    ),
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress display")] = False,
    transport: Annotated[
        str,
        typer.Option(
            "--transport",
            help="zenoh, or mavlink: per world a gateway process, the ArduPilot Rover "
            "emulator and a MAVLink controller over UDP",
        ),
    ] = "zenoh",
    foxglove: Annotated[
        int | None,
        typer.Option(
            "--foxglove",
            metavar="PORT",
            help="stream the run live to Foxglove: a WebSocket server on 127.0.0.1:PORT "
            "(every world its own vehicle; over MAVLink one gateway per world on PORT, "
            "PORT+1, ...); needs the foxglove extra",
        ),
    ] = None,
) -> None:
    """Gateway + simulated vehicles + PD controllers over Zenoh (or MAVLink) on 127.0.0.1,
    all three worlds at once; then the summary, the guarantee (the audit of this run's
    logs, ground truth) apart from how well the rover drove, and a PNG of the
    trajectories. Exit 0 only if there was no safety violation, the audit passed and
    every process ran until the end (a process that dies early fails the demo: its
    stderr is shown, exit status 1)."""
    from roverguard.gateway.plan import PlanError
    from roverguard.gateway.service import ConfigError
    from roverguard.sim.controllers import CONTROLLER_NAMES
    from roverguard.sim.vehicles import VEHICLE_KINDS
    from roverguard.sim.worlds import WORLD_NAMES

    world_names = _choices("demo", "--worlds", worlds, WORLD_NAMES, "world")
    controller = _choice("demo", "--controller", controller, CONTROLLER_NAMES, "controller")
    autopilots = ("ardupilot", "px4-zenoh", "px4-mavlink")
    vehicle = _choice("demo", "--vehicle", vehicle, (*VEHICLE_KINDS, *autopilots), "vehicle")
    transport_name = _choice("demo", "--transport", transport, ("zenoh", "mavlink"), "transport")
    if vehicle in autopilots:
        if transport_name == "mavlink" and vehicle == "px4-zenoh":
            _usage_error(
                "demo", "--vehicle px4-zenoh runs on PX4's Zenoh link, not --transport mavlink"
            )
        transport_name = "mavlink" if vehicle == "ardupilot" else vehicle
        vehicle = "ideal"
    elif transport_name == "mavlink" and vehicle != "ideal":
        _usage_error("demo", "--vehicle: over MAVLink the vehicle is the ArduPilot emulator")
    _positive("demo", "--time-scale", time_scale)
    _positive("demo", "--budget", budget)
    if foxglove is not None:
        if not 0 < foxglove < 65536:
            _usage_error("demo", f"--foxglove {foxglove}: a port is 1 to 65535")
        if transport_name not in ("zenoh", "mavlink"):
            _usage_error("demo", f"--foxglove: over Zenoh or MAVLink only, not {transport_name}")
        from roverguard.gateway.live_view import LiveViewError, import_foxglove

        try:
            import_foxglove()
        except LiveViewError as error:
            _usage_error("demo", f"--foxglove: {error}")
    if out.exists() and not out.is_dir():
        _usage_error("demo", f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        _usage_error("demo", f"--out {out}: cannot create the directory: {error.strerror}")

    from roverguard.gateway.live_view import LiveViewError
    from roverguard.sim.demo import run_demo

    try:
        result = run_demo(
            out,
            worlds=world_names,
            controller=controller,
            vehicle_kind=vehicle,
            time_scale=time_scale,
            budget_s=budget,
            progress=not quiet,
            transport=_demo_transport(transport_name),
            foxglove_port=foxglove,
        )
    except LiveViewError as error:  # e.g. the port is taken
        _usage_error("demo", f"--foxglove {foxglove}: {error}")
    except (ConfigError, PlanError) as error:
        # The options above are valid one by one; the gateway config the demo generates
        # from them can still be out of range (e.g. an extreme --time-scale).
        _usage_error(
            "demo",
            f"the options give an unusable gateway config or plan "
            f"(--time-scale {time_scale:g}, --out {out}): {error}",
        )
    typer.echo(result.summary)  # with the audit of this run's logs (only)
    if result.picture is not None:
        typer.echo(f"picture: {result.picture}")
    else:
        typer.echo("picture: skipped (install the plot extra: pip install 'roverguard[plot]')")
    for failure in result.failures:
        typer.echo(f"roverguard demo: FAILED: {failure}", err=True)
    raise typer.Exit(1 if result.violations or result.failures or not result.audit_ok else 0)


def _demo_transport(name: str) -> Transport:
    from roverguard.sim.demo import TRANSPORTS

    for transport in TRANSPORTS:
        if transport == name:
            return transport
    raise ValueError(f"unknown demo transport {name!r}")


plan_app = typer.Typer(no_args_is_help=True, help="Plans: validate a plan file.")
app.add_typer(plan_app, name="plan")


@plan_app.command("check")
def plan_check(
    file: Annotated[Path, typer.Argument(help="plan file, TOML or JSON")],
    A: Annotated[float, typer.Option("--A", help="maximum acceleration, m/s^2")] = 3.5,
    B: Annotated[float, typer.Option("--B", help="maximum braking, m/s^2")] = 1.5,
    T: Annotated[float, typer.Option("--T", help="decision period bound, s")] = 0.1,
    eps: Annotated[float, typer.Option("--eps", help="path width and goal radius, m")] = 1.0,
) -> None:
    """Load and validate a plan (errors name the file and field), then report waypoints
    whose speed window is too narrow for A, B, T, segments whose speed limits cannot be
    met in time, and kinks. Exit 1 on any finding, 2 if the file is invalid."""
    from roverguard.gateway.plan import (
        PlanError,
        check_limits,
        load_plan,
        speed_conflicts,
        tangent_breaks,
    )

    _model_params("plan check", {"A": A, "B": B, "T": T, "eps": eps})
    try:
        plan = load_plan(file)
    except PlanError as error:
        typer.echo(str(error), err=True)
        raise typer.Exit(2) from None
    narrow = check_limits(plan, A, B, T)
    conflicts = speed_conflicts(plan, A, B, eps)
    kinks = tangent_breaks(plan)
    typer.echo(
        f"plan {plan.name}: {len(plan.waypoints)} waypoints, {plan.segment_count} segments "
        f"(after splitting arcs), start {plan.start_id}"
    )
    for waypoint in narrow:
        typer.echo(f"  speed window too narrow at {waypoint}: needs vh - vl >= max(A, B) T")
    for conflict in conflicts:
        typer.echo(
            f"  {conflict.bound} limit of {conflict.to_id} unreachable from {conflict.from_id or 'rest'}: "
            f"needs {conflict.needed:.1f} m, has {conflict.available:.1f} m"
        )
    for kink in kinks:
        typer.echo(
            f"  kink at {kink.waypoint_id} ({kink.arriving_from} -> {kink.leaving_to}): "
            f"{kink.angle:+.3f} rad"
        )
    findings = len(narrow) + len(conflicts) + len(kinks)
    typer.echo("ok" if not findings else f"{findings} finding(s)")
    raise typer.Exit(1 if findings else 0)


def _model_params(command: str, values: dict[str, float]) -> None:
    """Validate A, B, T, eps as ``ModelParams``; an error names the option (``--A`` ...)."""
    import re

    import msgspec
    from roverguard.schemas.model import ModelParams

    try:
        msgspec.convert(values, ModelParams)
    except (msgspec.ValidationError, ValueError) as error:
        message = str(error)
        at = re.search(r" - at `\$\.(\w+)`$", message)
        name = at.group(1) if at else next((n for n in values if f"`{n}`" in message), None)
        if at is not None:
            message = message[: at.start()]
        option = f"--{name} {values[name]!r}" if name in values else "A, B, T, eps"
        _usage_error(command, f"{option}: {message}")


sim_app = typer.Typer(no_args_is_help=True, help="Simulation: the paper's study in-process.")
app.add_typer(sim_app, name="sim")


@sim_app.command("study")
def sim_study(
    worlds: Annotated[
        str, typer.Option(help="comma-separated worlds: rect, turns, clover")
    ] = "rect,turns,clover",
    controllers: Annotated[
        str,
        typer.Option(
            help="comma-separated controllers: BB, PD1, PD2, PD3, liveness, overspeed, random"
        ),
    ] = "BB,PD1,PD2,PD3,liveness",
    seeds: Annotated[str, typer.Option(help="comma-separated integer seeds")] = "1,2,3",
    vehicle: Annotated[str, typer.Option(help="bicycle or ideal")] = "bicycle",
    csv: Annotated[Path | None, typer.Option(help="write the table as CSV here")] = None,
    markdown: Annotated[Path | None, typer.Option(help="write the table as Markdown here")] = None,
) -> None:
    """Every world x controller x seed, in-process: the paper's Table II, measured."""
    from roverguard.sim.controllers import CONTROLLER_NAMES
    from roverguard.sim.vehicles import VEHICLE_KINDS
    from roverguard.sim.worlds import WORLD_NAMES

    world_names = _choices("sim study", "--worlds", worlds, WORLD_NAMES, "world")
    controller_names = _choices(
        "sim study", "--controllers", controllers, CONTROLLER_NAMES, "controller"
    )
    seed_list = _seed_list("sim study", "--seeds", seeds)
    vehicle = _choice("sim study", "--vehicle", vehicle, VEHICLE_KINDS, "vehicle")
    _output_file("sim study", "--csv", csv)
    _output_file("sim study", "--markdown", markdown)

    from roverguard.sim.study import study_main

    typer.echo(
        study_main(
            world_names,
            controller_names,
            seed_list,
            vehicle,
            processes=2,
            csv_path=csv,
            markdown_path=markdown,
        )
    )


fleet_app = typer.Typer(
    no_args_is_help=True, help="A fleet on one Zenoh network: router, live status, demo."
)
app.add_typer(fleet_app, name="fleet")


@fleet_app.command("router")
def fleet_router(
    listen: Annotated[
        list[str],
        typer.Option(
            "--listen", help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)"
        ),
    ],
) -> None:
    """A Zenoh router for the fleet (a Zenoh session in router mode; multicast scouting
    and gossip off): every sidecar gateway, vehicle, controller and status view connects
    to it. Runs until SIGINT/SIGTERM."""
    import signal
    import threading

    from roverguard.adapters.zenoh_fleet import serve_router

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        serve_router(
            listen,
            stop,
            lambda: typer.echo(
                f"roverguard fleet router: listening on {', '.join(listen)}", err=True
            ),
        )
    except Exception as error:  # zenoh.ZError: a bad endpoint, a port in use
        _usage_error("fleet router", f"--listen {' '.join(listen)}: {error}")


@fleet_app.command("status")
def fleet_status(
    connect: Annotated[
        list[str], typer.Option("--connect", help="the fleet's router, e.g. tcp/127.0.0.1:7447")
    ],
    prefix: Annotated[
        str, typer.Option("--prefix", help="the gateways' key prefix")
    ] = "roverguard",
    encoding: Annotated[str, typer.Option("--encoding", help="msgpack or json")] = "msgpack",
    once: Annotated[
        bool, typer.Option("--once", help="print the table once and exit (1 if none answered)")
    ] = False,
    wait: Annotated[
        float, typer.Option("--wait", help="with --once: seconds to wait for vehicles")
    ] = 2.0,
    expect: Annotated[
        int, typer.Option("--expect", help="with --once: stop waiting once this many answered")
    ] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="JSON instead of a table")] = False,
    interval: Annotated[float, typer.Option("--interval", help="refresh every S seconds")] = 1.0,
    stale_after: Annotated[
        float, typer.Option("--stale-after", help="a status older than S seconds is STALE")
    ] = 3.0,
) -> None:
    """Every vehicle's live status in one table, from <prefix>/*/status through the
    router: updating in place on a terminal, plain lines otherwise, once with --once."""
    import signal
    import threading

    import zenoh
    from roverguard.adapters.zenoh_bridge import session_config
    from roverguard.adapters.zenoh_fleet import FleetWatcher
    from roverguard.gateway.fleet_status import show

    codec = _choice("fleet status", "--encoding", encoding, ("msgpack", "json"), "encoding")
    _positive("fleet status", "--interval", interval)
    _positive("fleet status", "--stale-after", stale_after)
    if wait < 0:
        _usage_error("fleet status", f"--wait {wait}: must be >= 0")
    try:
        session = zenoh.open(session_config(mode="client", connect=list(connect)))
    except Exception as error:  # zenoh.ZError: bad endpoint
        _usage_error("fleet status", f"--connect {' '.join(connect)}: {error}")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        watcher = FleetWatcher(
            session, prefix=prefix, encoding="json" if codec == "json" else "msgpack"
        )
        watcher.query(timeout_s=max(wait, 0.5))
        if once:
            watcher.wait_for(expect if expect > 0 else 10**9, wait)
        code = show(
            watcher.snapshot,
            once=once,
            json_out=json_out,
            interval_s=interval,
            stale_after_s=stale_after,
            stop=stop,
        )
        watcher.close()
    finally:
        session.close()  # type: ignore[no-untyped-call]
    raise typer.Exit(code)


@fleet_app.command("demo")
def fleet_demo(
    rovers: Annotated[int, typer.Option("--rovers", help="how many rovers")] = 3,
    out: Annotated[
        Path, typer.Option("--out", help="directory for this run's logs, configs, plans")
    ] = Path("roverguard-fleet"),
    budget: Annotated[float, typer.Option("--budget", help="seconds of driving at most")] = 40.0,
    time_scale: Annotated[
        float, typer.Option("--time-scale", help="run the worlds this many times faster")
    ] = 1.0,
    controller: Annotated[str, typer.Option("--controller", help="BB, PD1, PD2, PD3, ...")] = "PD3",
    worlds: Annotated[str, typer.Option("--worlds", help="comma-separated: rect,turns,clover")] = (
        "rect,turns,clover"
    ),
    workers: Annotated[int, typer.Option("--workers", help="audit processes")] = 2,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no live table")] = False,
) -> None:
    """N simulated rovers on one Zenoh network: a router process, and per rover its own
    sidecar gateway, vehicle and PD controller (each a process, a client of the router),
    the worlds in turn. Judged on ground truth, then the logs audited in parallel. Exit 0
    only with no safety violation, a clean audit and every process running to the end."""
    from roverguard.sim.controllers import CONTROLLER_NAMES
    from roverguard.sim.worlds import WORLD_NAMES

    world_names = _choices("fleet demo", "--worlds", worlds, WORLD_NAMES, "world")
    controller = _choice("fleet demo", "--controller", controller, CONTROLLER_NAMES, "controller")
    if not 1 <= rovers <= 256:
        _usage_error("fleet demo", f"--rovers {rovers}: must be 1 to 256")
    if not 1 <= workers <= 256:
        _usage_error("fleet demo", f"--workers {workers}: must be 1 to 256")
    _positive("fleet demo", "--time-scale", time_scale)
    _positive("fleet demo", "--budget", budget)
    if out.exists() and not out.is_dir():
        _usage_error("fleet demo", f"--out {out}: exists and is not a directory")

    from roverguard.sim.fleet import run_fleet

    try:
        result = run_fleet(
            out,
            rovers=rovers,
            workers=workers,
            progress=not quiet,
            worlds=world_names,
            controller=controller,
            time_scale=time_scale,
            budget_s=budget,
        )
    except KeyboardInterrupt:
        typer.echo(
            "roverguard fleet demo: interrupted; every process it started is stopped", err=True
        )
        raise typer.Exit(130) from None
    except RuntimeError as error:  # the router or the gateways did not come up
        typer.echo(f"roverguard fleet demo: FAILED: {error}", err=True)
        raise typer.Exit(1) from None
    typer.echo(result.summary)
    for line in result.audit_lines:
        typer.echo(line)
    typer.echo(f"run: {result.out}")
    for failure in result.failures:
        typer.echo(f"roverguard fleet demo: FAILED: {failure}", err=True)
    failed = result.violations or result.failures or not result.audit_ok
    raise typer.Exit(1 if failed else 0)


def main() -> None:
    app()


if __name__ == "__main__":
    main()

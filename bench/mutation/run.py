"""Run one mutation session of the trusted core with cosmic-ray (bench/mutation/README.md).

    nice -n 19 python bench/mutation/run.py arith [--sessions DIR] [--report-only]

Reads ``bench/mutation/<name>.toml`` (a cosmic-ray config). An optional table
``[roverguard-mutation]`` restricts the run to named functions or methods (``functions =
["fallback_acceleration", "Engine._fallback"]``): their line ranges are resolved from the
source with ``ast`` at run time (so the filter follows the code, not stale line numbers)
and handed to cosmic-ray's line filter in a derived config written next to the session.

cosmic-ray mutates the module in place: the run refuses to start unless ``roverguard.*``
imports from this very tree (the tests must see the mutants) and the module is unchanged
from git HEAD, and checks afterwards that cosmic-ray restored it.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import os
import pathlib
import random
import re
import shlex
import sqlite3
import subprocess
import sys
import tomllib

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent.parent
BIN = pathlib.Path(sys.executable).parent
# The test command says ``python``: the interpreter that runs this script (its venv).
os.environ["PATH"] = f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"


def _function_ranges(source: pathlib.Path, names: list[str]) -> list[str]:
    """ "start-end" line ranges of the named top-level functions, Class.method s or
    module-level assignments."""
    tree = ast.parse(source.read_text())
    found: dict[str, ast.AST] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            found[node.name] = node
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            # a module-level constant built by code (``CTRL_MONITOR = Monitor(...)``)
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for target in targets:
                if isinstance(target, ast.Name):
                    found[target.id] = node
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef):
                    found[f"{node.name}.{item.name}"] = item
    missing = [n for n in names if n not in found]
    if missing:
        raise SystemExit(f"{source}: no function {missing}")
    return [f"{found[n].lineno}-{found[n].end_lineno}" for n in names]  # type: ignore[attr-defined]


def _check_tree(module_path: str) -> None:
    spec = importlib.util.find_spec("roverguard.gateway")
    if spec is None or spec.origin is None:
        raise SystemExit("roverguard is not importable: set PYTHONPATH (README)")
    imported = pathlib.Path(spec.origin).resolve().parent.parent
    if imported != ROOT:
        raise SystemExit(
            f"roverguard imports from {imported}, not {ROOT}: the tests would not see the mutants"
        )
    if subprocess.run(["git", "diff", "--quiet", "HEAD", "--", module_path], cwd=ROOT).returncode:
        raise SystemExit(f"{module_path} differs from HEAD: commit or restore it first")


ANNOTATION_SKIP = "annotation: never evaluated (from __future__ import annotations)"


def _annotation_spans(source: pathlib.Path) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) (row, col) of every annotation in a module that never evaluates
    them (``from __future__ import annotations``); [] for any other module."""
    tree = ast.parse(source.read_text())
    postponed = any(
        isinstance(node, ast.ImportFrom)
        and node.module == "__future__"
        and any(alias.name == "annotations" for alias in node.names)
        for node in tree.body
    )
    if not postponed:
        return []
    found: list[ast.expr] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.returns:
            found.append(node.returns)
        elif (isinstance(node, ast.arg) and node.annotation is not None) or isinstance(
            node, ast.AnnAssign
        ):
            found.append(node.annotation)
    return [
        ((n.lineno, n.col_offset), (n.end_lineno or n.lineno, n.end_col_offset or 0)) for n in found
    ]


def _skip_annotations(session: pathlib.Path, source: pathlib.Path) -> None:
    """Mark the mutants inside annotations skipped before sampling: with postponed
    evaluation an annotation is a string nobody evaluates (the engine's and the log's
    ``X | None`` gave dozens of such survivors, all equivalent), so they are counted
    apart, not run."""
    spans = _annotation_spans(source)
    db = sqlite3.connect(session)
    pending = db.execute(
        "SELECT job_id, start_pos_row, start_pos_col FROM mutation_specs"
        " WHERE job_id NOT IN (SELECT job_id FROM work_results)"
    ).fetchall()
    inside = [
        (job,)
        for job, row, col in pending
        if any(start <= (row, col) < end for start, end in spans)
    ]
    db.executemany(
        "INSERT INTO work_results (job_id, worker_outcome, output) VALUES (?, 'SKIPPED', ?)",
        [(job, ANNOTATION_SKIP) for (job,) in inside],
    )
    db.commit()
    print(f"annotations: skipped {len(inside)} mutants inside annotations", flush=True)


def _sample(session: pathlib.Path, fraction: float, seed: int) -> None:
    """Skip all but a seeded ``fraction`` of the pending mutants. The draw is over the
    mutants sorted by (operator, occurrence), not cosmic-ray's random job ids, so the
    same source, config and seed give the same sample."""
    db = sqlite3.connect(session)
    pending = db.execute(
        "SELECT m.job_id, m.operator_name, m.occurrence FROM mutation_specs m"
        " WHERE m.job_id NOT IN (SELECT job_id FROM work_results)"
    ).fetchall()
    pending.sort(key=lambda row: (row[1], row[2]))
    rng = random.Random(seed)
    keep = set(rng.sample(range(len(pending)), round(fraction * len(pending))))
    skipped = [(row[0],) for i, row in enumerate(pending) if i not in keep]
    db.executemany(
        "INSERT INTO work_results (job_id, worker_outcome, output) VALUES (?, 'SKIPPED', 'sampled out')",
        skipped,
    )
    db.commit()
    print(f"sample: kept {len(keep)} of {len(pending)} mutants (seed {seed})", flush=True)


def _reset_survivors(session: pathlib.Path, flaky: list[str]) -> None:
    """Mark the surviving mutants pending again (after new tests): a mutant the old
    tests killed stays killed, since the test command only gains tests. Mutants whose
    first failure was one of the ``flaky`` tests (pytest node ids) run again too: a
    kill by a test that fails on a loaded machine proves nothing."""
    db = sqlite3.connect(session)
    n = db.execute("DELETE FROM work_results WHERE test_outcome = 'SURVIVED'").rowcount
    for test in flaky:
        killed = db.execute(
            "SELECT job_id, output FROM work_results WHERE test_outcome = 'KILLED'"
        ).fetchall()
        again = [
            (job,)
            for job, output in killed
            if (found := re.search(r"^(?:FAILED|ERROR) (\S+)", output or "", re.M))
            and found.group(1) == test
        ]
        db.executemany("DELETE FROM work_results WHERE job_id = ?", again)
        print(f"recheck: {len(again)} mutants first killed by {test} to run again", flush=True)
    db.commit()
    print(f"recheck: {n} survivors to run again", flush=True)


def _summary(name: str, session: pathlib.Path) -> None:
    """killed / run over the mutants actually run (skipped and sampled-out ones apart)."""
    db = sqlite3.connect(session)
    total = db.execute("SELECT count(*) FROM work_items").fetchone()[0]
    rows = db.execute(
        "SELECT worker_outcome, test_outcome, output = 'timeout', output FROM work_results"
    ).fetchall()
    run = [r for r in rows if r[0] != "SKIPPED"]
    annotations = sum(1 for r in rows if r[0] == "SKIPPED" and r[3] == ANNOTATION_SKIP)
    killed = sum(1 for r in run if r[1] == "KILLED")
    timeouts = sum(1 for r in run if r[1] == "KILLED" and r[2])
    survived = sum(1 for r in run if r[1] == "SURVIVED")
    other = len(run) - killed - survived
    pending = total - len(rows)
    print(
        f"{name}: killed {killed} / {len(run)} run (of which {timeouts} by timeout), "
        f"survived {survived}, incompetent {other}, pending {pending}, "
        f"not run {len(rows) - len(run)} of {total} generated "
        f"({annotations} of them inside annotations)",
        flush=True,
    )
    # With -x, the first failing test file is the one that killed the mutant: the
    # configs list the existing tests first and tests/test_mutants.py last.
    by_file: dict[str, int] = {}
    for r in run:
        if r[1] == "KILLED" and not r[2]:
            found = re.search(r"^(?:FAILED|ERROR) (tests/[\w/]+\.py)", r[3] or "", re.M)
            key = found.group(1) if found else "other"
            by_file[key] = by_file.get(key, 0) + 1
    print(f"{name}: killed by (first failure): {dict(sorted(by_file.items()))}", flush=True)


def _baseline(config: dict) -> None:
    """The test command must pass on the unmutated tree, or every mutant would count as
    killed (a missing dependency, a wrong interpreter, a failing test)."""
    command = config["cosmic-ray"]["test-command"]
    print("+ baseline:", command, flush=True)
    done = subprocess.run(
        shlex.split(command),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=float(config["cosmic-ray"]["timeout"]),
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
    )
    if done.returncode:
        print(done.stdout[-3000:], done.stderr[-3000:])
        raise SystemExit("baseline failed: the test command does not pass on the unmutated tree")


def _exec(run_config: pathlib.Path, session: pathlib.Path, module_path: str) -> int:
    """cosmic-ray exec, then check that the module is back as in git HEAD (nonzero if
    not: it was left mutated)."""
    failed: subprocess.CalledProcessError | None = None
    try:
        _run(str(BIN / "cosmic-ray"), "exec", str(run_config), str(session))
    except subprocess.CalledProcessError as error:
        failed = error
    if subprocess.run(["git", "diff", "--quiet", "HEAD", "--", module_path], cwd=ROOT).returncode:
        print(f"WARNING: {module_path} was left mutated: git checkout -- {module_path}")
        return 2
    if failed is not None:
        raise failed
    return 0


def _run(*args: str) -> None:
    print("+", " ".join(args), flush=True)
    subprocess.run(args, cwd=ROOT, check=True)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("name", help="bench/mutation/<name>.toml")
    parser.add_argument("--sessions", default="/tmp/roverguard-mutation")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--recheck", action="store_true", help="re-run only the survivors")
    parser.add_argument("--init-only", action="store_true", help="count the mutants, run none")
    parser.add_argument(
        "--tests",
        nargs="+",
        metavar="FILE",
        help="with --recheck: run the survivors against these test files only",
    )
    parser.add_argument(
        "--flaky",
        action="append",
        default=[],
        metavar="NODEID",
        help="with --recheck: also re-run the mutants this test killed first",
    )
    args = parser.parse_args()
    config_path = HERE / f"{args.name}.toml"
    config = tomllib.loads(config_path.read_text())
    module_path = config["cosmic-ray"]["module-path"]
    sessions = pathlib.Path(args.sessions)
    sessions.mkdir(parents=True, exist_ok=True)
    session = sessions / f"{args.name}.sqlite"
    own = config.get("roverguard-mutation", {})
    functions = own.get("functions", [])
    text = config_path.read_text()
    if args.tests:
        # --recheck --tests FILES: the survivors of the whole command run against the
        # new test files only (they already passed the rest): same kills, less time.
        if not args.recheck:
            raise SystemExit("--tests goes with --recheck")
        old = config["cosmic-ray"]["test-command"]
        new = old[: old.index("tests/")] + " ".join(args.tests)
        text = text.replace(f'test-command = "{old}"', f'test-command = "{new}"')
        config["cosmic-ray"]["test-command"] = new
    derived = bool(functions or args.tests)
    run_config = sessions / f"{args.name}.derived.toml" if derived else config_path
    if derived and not args.report_only:
        if functions:
            ranges = _function_ranges(ROOT / module_path, functions)
            lines = ", ".join(f'"{r}"' for r in ranges)
            text += f'\n[cosmic-ray.filters.line-filter.lines]\n"{module_path}" = [{lines}]\n'
        run_config.write_text(text)
    if args.recheck:
        _check_tree(module_path)
        _baseline(config)
        _reset_survivors(session, args.flaky)
        if _exec(run_config, session, module_path):
            return 2
    elif not args.report_only:
        _check_tree(module_path)
        _baseline(config)
        _run(str(BIN / "cosmic-ray"), "init", "--force", str(run_config), str(session))
        if functions:
            _run(str(BIN / "cr-filter-lines"), "--config", str(run_config), str(session))
        if config["cosmic-ray"].get("filters", {}).get("operators-filter"):
            _run(str(BIN / "cr-filter-operators"), str(session), str(run_config))
        _skip_annotations(session, ROOT / module_path)
        if "sample" in own:
            _sample(session, float(own["sample"]), int(own.get("seed", 0)))
        if args.init_only:
            _run(str(BIN / "cr-report"), "--show-pending", str(session))
            return 0
        if _exec(run_config, session, module_path):
            return 2
    _run(str(BIN / "cr-report"), "--surviving-only", "--show-diff", str(session))
    _summary(args.name, session)
    return 0


if __name__ == "__main__":
    sys.exit(main())

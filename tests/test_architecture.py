"""The folders are the architecture (ARCHITECTURE.md): who may import whom, checked on
the source (every ``import`` and ``from ... import`` of roverguard's, at any depth)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("monitor", "gateway", "decisionlog", "audit", "adapters", "schemas", "sim", "deploy")
# package -> the roverguard packages it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "schemas": set(),
    "monitor": {"schemas"},  # the verified core: nothing of ours but the schemas
    "decisionlog": {"schemas"},
    "audit": {"schemas", "decisionlog"},  # independent of the core it audits
    "gateway": {"schemas", "monitor", "decisionlog", "audit", "adapters", "sim", "deploy"},
    "adapters": {"schemas", "monitor", "gateway"},
    "sim": {"schemas", "monitor", "gateway", "decisionlog", "audit", "adapters"},
    "deploy": set(),
}
# Single modules a package may import beyond its layer: the audit and the log's scene
# read plans with the gateway's plan parser (a plan is data: its graph, segments and
# limits), nothing else of the gateway.
ALLOWED_MODULES: dict[str, set[str]] = {
    "audit": {"roverguard.gateway.plan"},
    "decisionlog": {"roverguard.gateway.plan"},
}
# Modules of the gateway package the audit's and the log's may not reach either way.
RUNTIME = {"roverguard.gateway.runtime", "roverguard.gateway.service", "roverguard.gateway.engine"}
CORE_MAX_LINES = 600


def _imports(path: Path) -> list[tuple[int, str]]:
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out.extend((node.lineno, alias.name) for alias in node.names)
    return [(line, name) for line, name in out if name.split(".")[0] == "roverguard"]


def _files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_imports_only_what_its_layer_may(package: str) -> None:
    wrong = []
    for path in _files(package):
        for line, name in _imports(path):
            parts = name.split(".")
            target = parts[1] if len(parts) > 1 else ""
            if (
                target != package
                and target not in ALLOWED[package]
                and name not in ALLOWED_MODULES.get(package, set())
            ):
                wrong.append(f"{path.relative_to(ROOT)}:{line}: imports {name}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("package", ["audit", "decisionlog"])
def test_the_audit_and_the_log_import_no_runtime_module(package: str) -> None:
    wrong = [
        f"{path.relative_to(ROOT)}:{line}: imports {name}"
        for path in _files(package)
        for line, name in _imports(path)
        if any(name == m or name.startswith(m + ".") for m in RUNTIME)
    ]
    assert not wrong, "\n".join(wrong)


def test_no_core_file_is_over_600_lines() -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in _files("monitor")
        if (n := len(p.read_text().splitlines())) > CORE_MAX_LINES
    }
    assert not long, long


def test_the_checker_sees_a_forbidden_import(tmp_path: Path) -> None:
    """The check can fail: an import of the gateway from the core is found."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from roverguard.gateway.engine import Engine\n")
    assert _imports(bad) == [(2, "roverguard.gateway.engine")]

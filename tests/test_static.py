"""ruff and mypy (strict on the core, the gateway, the log, the audit and the schemas) as part of the suite.

mypy cannot follow setuptools' editable-install finder, so the check runs on a shadow
tree: a temporary ``roverguard/`` whose sub-packages are symlinks to the repository's
top-level folders, exactly the namespace the wheel installs.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("monitor", "gateway", "decisionlog", "audit", "adapters", "schemas", "sim", "deploy")


def _tool(name: str) -> list[str]:
    return [sys.executable, "-m", name]


def test_ruff_clean() -> None:
    result = subprocess.run(
        [*_tool("ruff"), "check", "--no-cache", "."], cwd=ROOT, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_formatted() -> None:
    result = subprocess.run(
        [*_tool("ruff"), "format", "--check", "--no-cache", "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.slow
def test_mypy_strict_on_core(tmp_path: Path) -> None:
    shadow = tmp_path / "roverguard"
    shadow.mkdir()
    for package in PACKAGES:
        (shadow / package).symlink_to(ROOT / package, target_is_directory=True)
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    result = subprocess.run(
        [
            *_tool("mypy"),
            "--config-file",
            str(tmp_path / "pyproject.toml"),
            "--cache-dir",
            str(tmp_path / ".mypy_cache"),
            "--explicit-package-bases",
            "-p",
            "roverguard.monitor",
            "-p",
            "roverguard.gateway",
            "-p",
            "roverguard.decisionlog",
            "-p",
            "roverguard.audit",
            "-p",
            "roverguard.schemas",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr

"""The gateway.toml pieces the process tests share: one place for the [engine] table
with the tests' model parameters, so a config written by a test differs from another
only in what that test is about."""

from __future__ import annotations

from roverguard.schemas.model import ModelParams

MODEL_PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
"""The model parameters of the test configs (docs/model.md, "Reference settings")."""


def engine_toml(
    vehicle: str = "rover1", extra: str = "", params: ModelParams = MODEL_PARAMS
) -> str:
    """The [engine] table for ``vehicle`` with ``params``; ``extra`` is more [engine]
    lines (each ending in a newline), written before [engine.params]."""
    return (
        f'[engine]\nvehicle = "{vehicle}"\n{extra}[engine.params]\n'
        f"A = {params.A}\nB = {params.B}\nT = {params.T}\neps = {params.eps}\n"
    )

"""Model constants the tests share (docs/model.md "Reference settings from the paper's
simulation")."""

from __future__ import annotations

from roverguard.schemas.model import ModelParams

PAPER = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
"""The paper's simulation settings."""

OTHER_ROVERS = (
    ModelParams(A=1.0, B=4.0, T=0.25, eps=0.5),  # gentle throttle, hard brakes, slow loop
    ModelParams(A=5.0, B=5.0, T=0.05, eps=2.0),  # brisk both ways, fast loop, wide goals
)
"""Rovers unlike the paper's, for properties that must hold for all A, B, T, eps > 0."""

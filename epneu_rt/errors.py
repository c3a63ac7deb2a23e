"""One documented exception hierarchy for epneu-rt.

Each subclasses a built-in so that both ``except ValueError`` and
``except EpneuError`` work (python-control's ``ControlDimension(ValueError)``).
"""
from __future__ import annotations


class EpneuError(Exception):
    """Base of every error raised by epneu-rt itself."""


class ConfigError(EpneuError, ValueError):
    """A configuration value is unusable. ``str()`` is the one line a user reads."""

    def __init__(self, key: str, problem: str):
        self.key = key
        self.problem = problem
        super().__init__(f"config error: {key}: {problem}")


class DesignError(EpneuError, ValueError):
    """The design math cannot be carried out for these inputs (tF <= 0, Q not PSD...)."""


class ArmingError(EpneuError):
    """The controller refuses to arm: the predicted nominal motion breaks a limit."""

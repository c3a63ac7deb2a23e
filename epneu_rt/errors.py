"""One documented exception hierarchy for epneu-rt.

Each subclasses a built-in so that both ``except ValueError`` and
``except EpneuError`` work (python-control's ``ControlDimension(ValueError)``).
"""
from __future__ import annotations


class EpneuError(Exception):
    """Base of every error raised by epneu-rt itself."""


class ConfigError(EpneuError, ValueError):
    """A configuration value is unusable. ``str()`` is what a user reads: one line per problem,
    ``config error: dotted.key: problem``.

    ``ConfigError(key, problem)`` is one problem; :meth:`collect` makes one error of several
    (validation reports them all). ``key``/``problem`` are the first; ``errors`` all of them.
    """

    def __init__(self, key: str, problem: str):
        self.key = key
        self.problem = problem
        self.errors: list[tuple[str, str]] = [(key, problem)]
        super().__init__(f"config error: {key}: {problem}")

    @classmethod
    def collect(cls, errors) -> "ConfigError":
        errors = list(errors) or [("<config>", "invalid")]
        exc = cls(*errors[0])
        exc.errors = errors
        exc.args = ("\n".join(f"config error: {k}: {p}" for k, p in errors),)
        return exc


class DesignError(EpneuError, ValueError):
    """The design math cannot be carried out for these inputs (tF <= 0, Q not PSD...)."""


class ArmingError(EpneuError):
    """The controller refuses to arm: the predicted nominal motion breaks a limit."""

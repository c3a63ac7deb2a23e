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


class ControllerFault(EpneuError):
    """A controller's own limit tripped (``epneu-calibrate``'s band around the start, say): the
    loop latches a fault of ``kind`` with the text as its ``error`` (outputs to the safe value in
    that cycle), as it does a ``HalError``'s kind."""

    def __init__(self, kind: str, detail: str):
        self.kind = kind
        super().__init__(detail)


class MissingExtra(EpneuError, ImportError):
    """A command needs an optional part of the installation (pyproject's
    ``[project.optional-dependencies]``: ``sweep``, ``report``, ``live``) that is not
    installed. ``str()`` is the one line a user reads: what is missing and the command that
    installs it."""

    def __init__(self, extra: str, needed_by: str, module: str):
        self.extra, self.needed_by, self.module = extra, needed_by, module
        super().__init__(f"{needed_by} needs the [{extra}] extra ({module} is not installed): "
                         f"pip install 'epneu-rt[{extra}]'")


def require_extra(extra: str, needed_by: str, *modules: str) -> None:
    """Raise :class:`MissingExtra` if one of ``modules`` cannot be imported; imports nothing
    (``importlib.util.find_spec``): a command checks at its start, then imports where it
    uses them."""
    from importlib.util import find_spec

    for module in modules:
        try:
            found = find_spec(module) is not None
        except (ImportError, ValueError):   # a missing parent package; a module set to None
            found = False
        if not found:
            raise MissingExtra(extra, needed_by, module)

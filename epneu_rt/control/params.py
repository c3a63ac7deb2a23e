"""The control layer's parameters are the schema's own sections.

A controller takes the ``controller`` section (``epneu_rt.config.schema.ControllerSection``:
``tf``, ``q``, ``kalman``, ``observer``, ``compensation``, ``cascade``...) and reads its
attributes once, at construction; the Kalman filter its ``kalman`` section. Every default is
written once, in the schema. This layer does not import the schema (the layer contract: the
configuration is built above the control layer); it reads any object with the section's
attributes. A configuration given as plain dicts (``config.load(..., typed=False)``) is read
through :func:`section`: an attribute view of the same mapping (no copy, no default).
"""
from __future__ import annotations

__all__ = ["section"]


class _View:
    """Attribute access to a plain-dict section (``view.kalman.r_position``); read-only."""

    __slots__ = ("_data",)

    def __init__(self, data: dict):
        object.__setattr__(self, "_data", data)

    def __getattr__(self, name):
        try:
            value = self._data[name]
        except KeyError:
            raise AttributeError(f"section has no key {name!r}") from None
        return _View(value) if isinstance(value, dict) else value

    def __setattr__(self, name, value):
        raise TypeError("a configuration section is read-only")

    def __repr__(self) -> str:
        return f"section({self._data!r})"


def section(value):
    """A section to read by attribute: a typed section (the schema's) as it is; a plain dict
    (the same keys) through an attribute view of it."""
    return _View(value) if isinstance(value, dict) else value

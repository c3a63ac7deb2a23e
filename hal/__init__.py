"""Hardware abstraction layer: interface in :mod:`hal.base`, one module per backend.

Backends are looked up by name (``hal.backend`` in the configuration) and
imported lazily, like python-can's interface table.
"""
from __future__ import annotations

import importlib

import epneu_rt  # noqa: F401  installs the compiled-or-pure selector (epneu_rt/_build.py) first

from .base import BenchBackend, HalConfigError, HalError, HalOperationError, Measurement

#: name -> (module, class)
BACKENDS = {
    "sim": ("hal.sim", "SimBackend"),
    "socketcan": ("hal.socketcan", "SocketCanBackend"),
}


def backend_class(name: str) -> type[BenchBackend]:
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise HalConfigError(f"unknown backend {name!r}; known: {', '.join(sorted(BACKENDS))}") from None
    return getattr(importlib.import_module(module_name), class_name)


__all__ = ["BACKENDS", "BenchBackend", "HalConfigError", "HalError", "HalOperationError",
           "Measurement", "backend_class"]

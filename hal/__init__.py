"""Hardware abstraction layer: interface in :mod:`hal.base` (template methods around the
backends' hooks), one module per backend, and :mod:`hal.samples` (a sensor stream's
bookkeeping, bus-free).

Backends are looked up by name (``hal.backend`` in the configuration) and
imported lazily, like python-can's interface table. This package imports
nothing from ``epneu_rt``: the sim backend is handed its simulated world by
whoever builds it (``epneu_rt.assemble``), the CAN backend its DBC path.
"""
from __future__ import annotations

import importlib
import os

from .base import (BenchBackend, HalConfigError, HalError, HalOperationError, HalStateError, HalTimeoutError,
                   Measurement)

#: name -> (module, class)
BACKENDS = {
    "sim": ("hal.sim", "SimBackend"),
    "socketcan": ("hal.socketcan", "SocketCanBackend"),
}

#: the bench's frame layout, shipped with the package (``can.dbc: epneu.dbc``)
DEFAULT_DBC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "epneu.dbc")


def locate_dbc(path: str) -> str:
    """``path`` if it exists; else, for a relative path whose file name is the shipped layout's,
    the shipped copy (an absolute path means that file and no other)."""
    if (not os.path.isabs(path) and not os.path.exists(path)
            and os.path.basename(path) == os.path.basename(DEFAULT_DBC)):
        return DEFAULT_DBC
    return path


def backend_class(name: str) -> type[BenchBackend]:
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise HalConfigError(f"unknown backend {name!r}; known: {', '.join(sorted(BACKENDS))}") from None
    return getattr(importlib.import_module(module_name), class_name)


__all__ = ["BACKENDS", "DEFAULT_DBC", "locate_dbc", "BenchBackend", "HalConfigError", "HalError", "HalOperationError",
           "HalStateError", "HalTimeoutError", "Measurement", "backend_class"]

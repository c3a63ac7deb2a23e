"""Build the parts of a run from a validated configuration: the bench backend (with its
simulated world for ``hal.backend: sim``), the controller.

The one place where configuration meets the HAL: ``hal`` imports nothing from
``epneu_rt``, so the sim backend is handed its world and the CAN backend its DBC path here.
"""
from __future__ import annotations

from hal import HalConfigError, backend_class

from .control.controller import build_controller
from .config import dbc_path
from .errors import ConfigError

__all__ = ["build_backend", "build_controller"]

def build_backend(cfg: dict):
    """The configured bench backend, not yet opened. Raises ConfigError naming ``hal``."""
    name = cfg["hal"]["backend"]
    try:
        if name == "sim":
            from .sim.world import world_from_config

            return backend_class("sim")(world_from_config(cfg), 1.0 / cfg["loop"]["rate_hz"])
        if name == "socketcan":
            return backend_class("socketcan")(cfg, dbc_path=dbc_path(cfg))
        return backend_class(name)(cfg)
    except (HalConfigError, ValueError) as exc:
        raise ConfigError("hal", str(exc)) from None

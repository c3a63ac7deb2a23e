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

__all__ = ["build_backend", "build_controller", "socketcan_backend"]

#: the ``can.*`` keys the CAN backend takes as keyword arguments of the same name
SOCKETCAN_KEYS = ("interface", "channel", "bitrate", "ids", "stale_after_s", "max_tx_failures",
                  "max_bad_frames_per_s", "bad_frames_window_s", "receive_own_messages", "open_timeout_s",
                  "status_period_s", "kernel_filters", "tx_timeout_s", "bus_options")


def socketcan_backend(cfg):
    """The CAN backend (:class:`hal.socketcan.SocketCanBackend`) with the configuration's values:
    its ``can.*`` keys, the DBC path resolved, ``safety.safe_voltage``, ``load.enabled`` and the
    loop's sample period. Raises the HAL's own errors (:func:`build_backend` words them)."""
    c = cfg["can"]
    return backend_class("socketcan")(
        **{k: c[k] for k in SOCKETCAN_KEYS}, dbc_path=dbc_path(cfg),
        safe_voltage=cfg["safety"]["safe_voltage"], load_enabled=cfg["load"]["enabled"],
        sample_period_s=1.0 / cfg["loop"]["rate_hz"])


def build_backend(cfg: dict):
    """The configured bench backend, not yet opened. Raises ConfigError naming ``hal``."""
    name = cfg["hal"]["backend"]
    try:
        if name == "sim":
            from .sim.world import world_from_config

            return backend_class("sim")(world_from_config(cfg), 1.0 / cfg["loop"]["rate_hz"])
        if name == "socketcan":
            return socketcan_backend(cfg)
        return backend_class(name)(cfg)
    except (HalConfigError, ValueError) as exc:
        raise ConfigError("hal", str(exc)) from None

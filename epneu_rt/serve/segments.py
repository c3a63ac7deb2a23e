"""What the daemon's one loop switches between (:class:`epneu_rt.runtime.segment.Segment`):
the idle segment (its controller: the position hold or 0 V, ``serve.idle``) and an
experiment (the configured controller, its recorder and summary, and the idle segment that
follows it, built when it arms so that the switch back does nothing but swap)."""
from __future__ import annotations

import threading

from .. import config as config_mod
from ..control.controller import _Base
from ..control.hold import HoldController, flow_gain_ratio
from ..control.model import controller_model_section
from ..runtime.segment import Segment


class IdleController(_Base):
    """The idle segment's "controller" with ``serve.idle: safe_value``: u = 0 every cycle (both servo-distributors at 0 V,
    their neutral; with a ``safety.safe_voltage`` other than 0 a fault's safe state differs
    from idle's). It keeps the latest sample for the next experiment's design (``m_last``)."""

    kind = "idle"

    def __init__(self, cfg):   # no design: nothing of _Base.__init__ is needed
        self.period = 1.0 / cfg["loop"]["rate_hz"]
        self.tf = float(cfg["controller"]["tf"])
        self.u_max = float(cfg["limits"]["u_max"])
        self._reset_signals()
        self._comp_valve = False    # _Base.applied() reads it (the pure source has no C default)
        self.m_last = None

    def step(self, t, m):
        self.m_last = m
        self.y_hat = m.position
        return 0.0


def idle_controller(cfg):
    """The idle segment's controller (``serve.idle``): the position hold, its gains set for
    the flow per volt the controller's model knows, or 0 V."""
    if cfg["serve"]["idle"] != "hold":
        return IdleController(cfg)
    model = controller_model_section(cfg["plant"], cfg["controller"]["model"])
    return HoldController(rate_hz=cfg["loop"]["rate_hz"], tf=cfg["controller"]["tf"], u_max=cfg["limits"]["u_max"],
                          valve_offset=cfg["controller"]["compensation"]["valve_offset"],
                          flow_ratio=flow_gain_ratio(model["psi_plus"], config_mod.PSI_PLUS))


def idle_segment(idle_cfg) -> Segment:
    """An idle segment: until switched, never ends by itself; a fault stays latched in it
    (``idle_cfg``: the daemon's configuration with ``safety.on_fault: stay``)."""
    return Segment("idle", idle_cfg, idle_controller(idle_cfg), None, duration=0.0, exit_on_fault=False)


class Experiment:
    """One experiment of the daemon: its configuration, log, summary and (once armed) its
    segment, whose ``then`` is the idle segment after it."""

    def __init__(self, n, stamp, cfg, sets, duration, mcap, summary):
        self.n, self.stamp, self.cfg, self.sets, self.duration = n, stamp, cfg, sets, duration
        self.id = f"e{n:03d}"
        self.mcap, self.summary_path = mcap, summary
        self.segment = None         # the loop's Segment, once armed
        self.recorder = None
        self.lock = None
        self.pred = None
        self.done = threading.Event()   # closed and summarised (or discarded)
        self.predicted_x0 = None    # x(0) of the design the arming prediction checked
        self.result = None          # the reply's summary of how it ended
        self.wall0 = 0.0

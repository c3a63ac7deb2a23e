"""A segment of the loop: one controller with its supervisor, recorder and figures.

The loop (:class:`epneu_rt.runtime.loop.Runtime`) runs one segment at a time. A plain
``epneu-run`` is one segment from the first cycle to the last; a serving daemon's loop runs
for the daemon's life and switches segments (the idle hold, an experiment, the idle hold
again) at a cycle boundary, as ros2_control's controller manager switches controllers
within one update of its loop: ``Runtime.switch(segment)`` from any thread, applied at the
top of the next cycle, so that no cycle is lost in a transition.

What a segment holds (its own, for its stretch of the loop):

* the controller (``ctl``: ``step(t, m)`` on the segment's own time, 0 at its first cycle),
  the recorder (``rec``, or None), a fresh :class:`~epneu_rt.runtime.supervisor.Supervisor`
  built from the segment's configuration, the tracking figures and the two timing
  histograms;
* ``duration`` (s, 0 = until switched or stopped), ``exit_on_fault`` (a fault ends the
  segment), ``then`` (the segment the loop goes on with when this one ends by itself: its
  duration, a fault, ``Runtime.end_segment``; None: the run ends), ``stop_row`` (False: its
  recorder gets no row of the final safe write, whatever it asks: a daemon's logs hold the
  control cycles only);
* the design it starts from (``design``, ``m0``) and when it was made (``armed_at``,
  CLOCK_MONOTONIC s, for the first cycle's start delay; None: the segment's own start).

When the segment has ended (``ended`` set), the loop has filled in its results: ``cycles``,
``overruns`` (deadlines in its stretch that ran no cycle), ``stop_reason``, the faults (its
supervisor's), ``record_failure``, ``stop_rows``, ``loop_wall_s``, ``k0`` (the loop's index
of its first cycle), ``missed_before`` (deadlines between the last cycle before it and its
first: overruns of the loop, as one loop has no gap of its own) and ``switch_us`` (the
boundary's own work: the safe write, the stop row, the swap). :meth:`timing` and
:meth:`fault_list` give them as a run's summary does (``epneu_rt.session.build_summary``
takes a segment where it takes a Runtime).

Not on the hot path: the loop reads a segment only at its boundaries.
"""
from __future__ import annotations

import threading

from ..record import jsonable
from .load import LoadReference
from .metrics import Histogram, OnlineStats
from .supervisor import Supervisor


class Segment:
    """One stretch of the loop (module docstring). ``kind``: what it is (``run``, ``idle``,
    ``experiment``); ``name``: which one (an experiment's id), named by a fault it carries."""

    def __init__(self, kind, cfg, controller, recorder=None, *, name=None, duration=None,
                 exit_on_fault=None, then=None, design=None, m0=None, armed_at=None, stop_row=True):
        lc = cfg["loop"]
        self.kind = kind
        self.name = name if name is not None else kind
        self.cfg = cfg
        self.ctl = controller
        self.rec = recorder
        self.period = 1.0 / lc["rate_hz"]
        self.mode, self.trigger = lc["mode"], lc["trigger"]
        self.duration = float(lc["duration"] if duration is None else duration)
        self.n_max = int(round(self.duration / self.period)) if self.duration > 0 else -1   # cycles; -1 none
        self.exit_on_fault = (cfg["safety"]["on_fault"] == "exit") if exit_on_fault is None else bool(exit_on_fault)
        self.record_on_error_safe = cfg["record"]["on_error"] == "safe"
        self.then = then
        self.stop_row = stop_row     # False: no row of the safe write after its last cycle, whatever the recorder
        self.sup = Supervisor(cfg["safety"], cfg["loop"]["rate_hz"], cfg["sensors"]["position_resolution"])
        # the load actuator's reference from the segment's t = 0 (None: the load is not commanded)
        self.load_on = bool(cfg["load"]["enabled"])
        self.load_ref = LoadReference(cfg["disturbance"]) if self.load_on else None
        self.stats = OnlineStats(controller.tf, self.period, cfg["limits"]["u_max"])
        self.compute = Histogram()
        self.wakeup = Histogram()
        self.design, self.m0, self.armed_at = design, m0, armed_at
        # the results, filled in by the loop
        self.k0 = -1                 # the loop's index of its first cycle (-1: it never ran)
        self.missed_before = 0
        self.switch_us = 0.0
        self.cycles = 0
        self.overruns = 0
        self.max_overrun_streak = 0
        self.repeated_faults = 0
        self.start_delay_s = -1.0
        self.stop_reason = None
        self.record_failure = None
        self.stop_rows = 0
        self.loop_wall_s = 0.0
        self.realtime, self.realtime_warnings = {}, []
        self.refused = None          # why a switch() to it was not made (it never ran)
        self.started = threading.Event()   # its first cycle runs (or it was refused)
        self.ended = threading.Event()     # its results are in

    @property
    def ran(self) -> bool:
        return self.k0 >= 0

    def timing(self) -> dict:
        """As :meth:`epneu_rt.runtime.loop.Runtime.timing`, for this segment."""
        return timing_of(self, self.realtime, self.realtime_warnings)

    def fault_list(self) -> list:
        return fault_list_of(self.sup)


def timing_of(run, realtime, realtime_warnings) -> dict:
    """A run's (a Runtime's or an ended segment's) timing, as the summary's ``timing``."""
    return {"mode": run.mode, "trigger": run.trigger, "rate_hz": 1.0 / run.period,
            "cycles": run.cycles, "overruns": run.overruns,
            "start_delay_s": run.start_delay_s if run.start_delay_s >= 0.0 else None,
            "max_overrun_streak": run.max_overrun_streak, "repeated_faults": run.repeated_faults,
            "compute_us": run.compute.summary(), "wakeup_latency_us": run.wakeup.summary(),
            "realtime": dict(realtime), "realtime_warnings": list(realtime_warnings)}


def fault_list_of(sup) -> list:
    """A supervisor's latched faults, as the summary's ``faults``."""
    return [{"t": t, "kind": k, "detail": jsonable(d)} for t, k, d in sup.faults]

"""Fault injection for the simulated world (``sim.faults``: list of {kind, start, duration, value}).

A fault is active for start <= t < start + duration (the world's time):

=============  ==========================================================  ==================
kind           effect                                                      value (default)
=============  ==========================================================  ==================
dropout        no new sample: the last one is repeated (same seq)          -
stuck          sensor frozen: last values repeated with a new seq          -
spike          position reading offset by value                            m (0.01)
nan            position reads NaN                                          -
pressure_fail  p_P reads value (supply failure seen by the sensor)         Pa (0.2e5)
valve_stuck    the valves ignore commands and hold value                   V (2.0)
stall          realtime: sampling blocks the calling thread for            -
               ``duration`` (wall clock); fast mode: the loop's simulated
               clock skips those cycles (epneu_rt.runtime.clocks.SimClock)
=============  ==========================================================  ==================

With faults configured the world samples at read time (``sample_ahead`` False), a sample
every read, so that the sensors' noise sequence does not depend on the faults.
"""
from __future__ import annotations

import math
import time

from .wrapper import WorldWrapper

KINDS = ("dropout", "stuck", "spike", "nan", "pressure_fail", "valve_stuck", "stall")
DEFAULT_VALUE = {"spike": 0.01, "pressure_fail": 0.2e5, "valve_stuck": 2.0}


class FaultyWorld(WorldWrapper):
    """A world (:class:`epneu_rt.sim.world.SimWorld`) with faults injected into its sensors
    and valves. Same protocol as the world it wraps (hal.sim.World)."""

    sample_ahead = False

    def __init__(self, world, faults: list[dict]):
        WorldWrapper.__init__(self, world)
        self.faults = [dict(f, value=f["value"] if f.get("value") is not None else DEFAULT_VALUE.get(f["kind"]))
                       for f in faults]
        for f in self.faults:
            if f["kind"] not in KINDS:
                raise ValueError(f"unknown fault kind {f['kind']!r}; known: {', '.join(KINDS)}")
        self._stalled: set[int] = set()
        self._last = None

    def reset(self) -> None:
        self.world.reset()
        self._stalled.clear()
        self._last = None

    def advance(self, duration: float, u: float) -> None:
        t = self.world.t
        for f in self.faults:
            if f["kind"] == "valve_stuck" and _active(f, t):
                u = f["value"]
        self.world.advance(duration, u)

    def sample(self, seq: int):
        t = self.world.t
        for i, f in enumerate(self.faults):
            if f["kind"] == "stall" and i not in self._stalled and _active(f, t):
                self._stalled.add(i)
                time.sleep(f["duration"])
        m = self.world.sample(seq)
        for f in self.faults:
            if not _active(f, t):
                continue
            kind = f["kind"]
            if kind == "dropout" and self._last is not None:
                return self._last
            if kind == "stuck" and self._last is not None:
                last = self._last
                m.position, m.p_P, m.p_N = last.position, last.p_P, last.p_N
                m.velocity, m.acceleration = last.velocity, last.acceleration
            elif kind == "spike":
                m.position += f["value"]
            elif kind == "nan":
                m.position = math.nan
            elif kind == "pressure_fail":
                m.p_P = f["value"]
        self._last = m
        return m



def _active(f, t) -> bool:
    return f["start"] <= t + 1e-12 < f["start"] + f["duration"]

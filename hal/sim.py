"""``sim`` backend: the bench as software (plant-in-the-loop).

Integrates eq. (1) of the paper with the bench's flow polynomials between
cycles (zero-order hold on u; RK4 with ``sim.substeps`` sub-steps, see
:mod:`epneu_rt.plant`), applies the configured external force, models the
sensors (``sensors.*``) and the hard end stops. Time is the loop's: the plant is
advanced to ``now`` with the last command before it is sampled, so the backend runs
unchanged in wall-clock and in simulated time. ``after_cycle(now)`` integrates the coming
period and takes the next sample (a real bench's sensor node has its frame ready before the
deadline), so ``read`` only hands it over; a read at another time (arming, a late cycle)
advances and samples on the spot. With fault injection configured, ``read`` samples itself.

Fault injection (``sim.faults``: list of {kind, start, duration, value}),
active for start <= t < start + duration:

=============  ==========================================================  ==================
kind           effect                                                      value (default)
=============  ==========================================================  ==================
dropout        no new sample: read() repeats the last one (same seq)       -
stuck          sensor frozen: last values repeated with a new seq          -
spike          position reading offset by value                            m (0.01)
nan            position reads NaN                                          -
pressure_fail  p_P reads value (supply failure seen by the sensor)         Pa (0.2e5)
valve_stuck    the valves ignore commands and hold value                   V (2.0)
stall          read() blocks the calling thread for ``duration`` (wall)    -
=============  ==========================================================  ==================

Limits: one plant, one process; no CAN timing; the stall fault blocks in
wall-clock time only (it is meant for realtime-mode tests).
"""
from __future__ import annotations

import math
import time

from epneu_rt.model import BenchParams
from epneu_rt.plant import Disturbance, Plant, SensorModel

from .base import BenchBackend, HalConfigError, Measurement

_DEFAULT_VALUE = {"spike": 0.01, "pressure_fail": 0.2e5, "valve_stuck": 2.0}


class SimBackend(BenchBackend):
    name = "sim"
    supports_fast = True

    def __init__(self, cfg: dict):
        try:
            params = BenchParams.from_config(cfg["plant"])
            self.plant = Plant(params, Disturbance(cfg["disturbance"]), cfg["sim"]["substeps"])
        except (KeyError, ValueError) as exc:
            raise HalConfigError(f"sim backend: {exc}") from None
        self.sensors_cfg = cfg["sensors"]
        # a read after a stall (an overrun in realtime mode) integrates the gap in pieces of
        # at most one loop period, so that the RK4 sub-step stays what sim.substeps promises
        self._period = 1.0 / float(cfg.get("loop", {}).get("rate_hz", 1000.0))
        self._max_gap = 1.5 * self._period
        self.faults = [dict(f, value=f["value"] if f["value"] is not None else _DEFAULT_VALUE.get(f["kind"]))
                       for f in cfg["sim"]["faults"]]
        self._stalled = set()
        self._opened = False
        self.reset_counters()

    def reset_counters(self):
        self.samples = 0
        self.commands = 0

    # --- contract -----------------------------------------------------------
    def open(self) -> None:
        self.plant.reset()
        self.sensors = SensorModel(self.sensors_cfg)
        self._u = 0.0
        self._seq = 0
        self._last = None
        self._next = None   # the sample for the next read, taken after the last cycle
        self._stalled.clear()
        self._opened = True

    def _advance_to(self, target: float) -> None:
        """Integrate the plant to ``target`` with the command held (ZOH)."""
        plant = self.plant
        gap = target - plant.t
        if gap < 1e-9:  # already there (after_cycle did it); float residue is not a step
            return
        u = self._u
        for f in self.faults:
            if f["kind"] == "valve_stuck" and self._active(f, plant.t):
                u = f["value"]
        if gap > self._max_gap:
            self._advance_long(gap, u)
        else:
            plant.advance(gap, u)

    def after_cycle(self, now: float) -> None:
        # the command written at `now` holds over the coming period; the world, not the loop,
        # integrates it, and the sensors sample the result (as a bench's sensor node has its
        # frame ready before the deadline: read() only hands it over)
        self._advance_to(now + self._period)
        if not self.faults:
            self._next = self.sensors.sample(self.plant, self._seq + 1)

    def read(self, now: float) -> Measurement:
        if not self.faults:  # hot path: no fault injection configured
            plant = self.plant
            m = self._next
            self._next = None
            if m is None or now - plant.t > 1e-9:   # no sample ready for `now` (arming, a late cycle)
                self._advance_to(now)
                m = self.sensors.sample(plant, self._seq + 1)
            self._seq = m.seq
            self.samples += 1
            self._last = m
            return m
        plant = self.plant
        self._advance_to(now)
        t = plant.t
        for i, f in enumerate(self.faults):
            if f["kind"] == "stall" and i not in self._stalled and self._active(f, t):
                self._stalled.add(i)
                time.sleep(f["duration"])
        # a sample every read, so that the noise sequence does not depend on faults
        m = self.sensors.sample(plant, self._seq + 1)
        for f in self.faults:
            if not self._active(f, t):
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
        self._seq += 1
        self.samples += 1
        self._last = m
        return m

    def write(self, u_P: float, u_N: float, now: float) -> None:
        # eq. (1) has one input u = u_P = -u_N; a mismatched pair is averaged
        self._u = 0.5 * (u_P - u_N)
        self.commands += 1

    def safe_state(self) -> None:
        self._u = 0.0

    def close(self) -> None:
        self._u = 0.0
        self._opened = False

    def wait_for_sample(self, timeout: float) -> bool:
        return True  # a sample is always there: the plant is sampled on demand

    def stats(self) -> dict:
        return {"samples": self.samples, "commands": self.commands, "end_stop_hit": self.plant.at_stop}

    # --- helpers ------------------------------------------------------------
    def _advance_long(self, gap: float, u: float) -> None:
        """Integrate a gap longer than 1.5 periods in equal pieces of at most one period."""
        plant = self.plant
        n = int(math.ceil(gap / self._period))
        end = plant.t + gap
        piece = gap / n
        for _ in range(n - 1):
            plant.advance(piece, u)
        plant.advance(end - plant.t, u)

    @staticmethod
    def _active(f, t) -> bool:
        return f["start"] <= t + 1e-12 < f["start"] + f["duration"]

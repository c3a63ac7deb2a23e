"""The perturbation actuator's force reference (issue 27): the ``disturbance`` section as the
load's reference F_ext,ref(t), with t the experiment's own time (its t = 0 is the loop's first
cycle; in serve mode each experiment's), and its limits checked before arming.

Kinds as the simulated plant's (epneu_rt/sim/plant.py ``Disturbance``, which the runtime layer
does not import): ``sine`` a sin(w t + phase), ``step`` amplitude from ``at`` on, ``constant``.
"""
from __future__ import annotations

import math


class LoadReference:
    """F_ext,ref(t), N. ``terms``: the disturbance section (a sequence of mappings)."""

    def __init__(self, terms):
        self.sines = tuple((float(t["amplitude"]), float(t["omega"]), float(t["phase"]))
                           for t in terms if t["kind"] == "sine")
        self.steps = tuple((float(t["amplitude"]), float(t["at"])) for t in terms if t["kind"] == "step")
        self.const = float(sum(t["amplitude"] for t in terms if t["kind"] == "constant"))

    def force(self, t: float) -> float:
        f = self.const
        for a, w, ph in self.sines:
            f += a * math.sin(w * t + ph)
        for a, at in self.steps:
            if t >= at:
                f += a
        return f

    def bounds(self, period: float) -> tuple[float, float]:
        """(max |F_ext,ref| N, max |dF_ext,ref/dt| N/s) over any experiment, as commanded once a
        period: bounds, not the exact maxima (the sines' amplitudes add; a step is its whole
        amplitude within one period)."""
        peak = abs(self.const) + sum(abs(a) for a, _, _ in self.sines) + sum(abs(a) for a, _ in self.steps)
        rate = sum(abs(a * w) for a, w, _ in self.sines) + sum(abs(a) for a, _ in self.steps) / period
        return peak, rate


def load_violations(cfg) -> list[str]:
    """Why the load may not follow the disturbance section (``load.max_force``,
    ``load.max_rate``); empty when it can, or when the load is not commanded."""
    load = cfg["load"]
    if not load["enabled"]:
        return []
    peak, rate = LoadReference(cfg["disturbance"]).bounds(1.0 / cfg["loop"]["rate_hz"])
    out = []
    if peak > load["max_force"]:
        out.append(f"load.max_force: the disturbance section asks the load for up to {peak:g} N, "
                   f"above load.max_force = {load['max_force']:g} N")
    if rate > load["max_rate"]:
        out.append(f"load.max_rate: the disturbance section asks the load for up to {rate:g} N/s, "
                   f"above load.max_rate = {load['max_rate']:g} N/s")
    return out

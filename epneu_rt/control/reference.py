"""Reference trajectories y_ref(t) with derivatives up to the third.

Each reference is a small object with ``at(t) -> (y, y', y'', y''')``; the
controller needs the third derivative because the corrected Psi contains it. The
constructors take every value (their defaults are the schema's, ``reference``:
epneu_rt/config/schema.py); :func:`from_config` builds one from its section.
"""
from __future__ import annotations

import math


class Sine:
    """y = offset + amplitude * sin(omega t + phase)."""

    def __init__(self, amplitude, omega, offset, phase):
        self.a, self.w, self.offset, self.phase = float(amplitude), float(omega), float(offset), float(phase)

    def at(self, t):
        a, w = self.a, self.w
        s = math.sin(w * t + self.phase)
        c = math.cos(w * t + self.phase)
        return self.offset + a * s, a * w * c, -a * w * w * s, -a * w * w * w * c


class Constant:
    def __init__(self, value):
        self.value = float(value)

    def at(self, t):
        return self.value, 0.0, 0.0, 0.0


class SmoothStep:
    """Septic (7th-order) polynomial from start_value to end_value over [start, start+duration].

    Position, velocity, acceleration and jerk are continuous everywhere (zero
    up to the third derivative at both ends), so the jerk-level controller
    sees no impulse.
    """

    def __init__(self, start_value, end_value, start, duration):
        self.y0, self.y1 = float(start_value), float(end_value)
        self.t0, self.T = float(start), float(duration)

    def at(self, t):
        tau = (t - self.t0) / self.T
        if tau <= 0.0:
            return self.y0, 0.0, 0.0, 0.0
        if tau >= 1.0:
            return self.y1, 0.0, 0.0, 0.0
        h = self.y1 - self.y0
        T = self.T
        # s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7
        t2 = tau * tau
        t3 = t2 * tau
        t4 = t3 * tau
        s = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
        ds = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
        dds = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
        ddds = tau * (840.0 - 5040.0 * tau + 8400.0 * t2 - 4200.0 * t3)
        return self.y0 + h * s, h * ds / T, h * dds / (T * T), h * ddds / (T * T * T)


KINDS = {"sine": Sine, "constant": Constant, "smooth_step": SmoothStep}


def from_config(section):
    """The reference a ``reference`` section (a mapping with ``kind``) describes."""
    kw = {k: v for k, v in section.items() if k != "kind"}
    return KINDS[section["kind"]](**kw)

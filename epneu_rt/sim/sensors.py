"""The bench's sensors as the controller sees them (part of the simulated world)."""
from __future__ import annotations

import math
import random

import cython

from hal.base import Measurement

if cython.compiled:  # C's libm, the same functions Python's math module calls
    from cython.cimports.libc.math import cos as _cos, isinf as _isinf, log as _log, rint as _rint, sin as _sin
    from cython.cimports.libc.math import sqrt as _sqrt
else:
    from math import cos as _cos, log as _log, sin as _sin, sqrt as _sqrt

_TWOPI = 2.0 * math.pi  # as random.TWOPI
_NAN = math.nan


def _quantised(y, res):
    """``round(y / res) * res`` (y not NaN, res > 0). Compiled, without a Python int between:
    C's rint in the default rounding mode is Python's round, half to even, on the same double
    (exact: a double's integer value converts back exactly), ``+ 0.0`` makes rint's -0.0 the
    +0 of Python's int 0; an infinite quotient takes Python's round (its OverflowError)."""
    q = y / res
    if cython.compiled and not _isinf(q):
        return (_rint(q) + 0.0) * res
    return round(q) * res


class SensorModel:
    """Sensors of the bench, seen by the controller.

    ``ideal``: exact y, v and acceleration, exact pressures. Otherwise the
    bench's sensors: position quantised to ``position_resolution`` (m),
    pressures with Gaussian noise of ``pressure_noise`` Pa standard deviation
    (seeded), no velocity or acceleration.

    Calibration offsets (the bench twin): ``position_offset`` (m) is added to the
    position reading (before quantisation), ``pressure_offset`` (Pa) to both pressure
    readings, ideal or not; 0 (the schema's default) leaves the readings untouched.

    The load cell (``load_force_noise``, N standard deviation): Gaussian noise on the
    perturbation actuator's force as read (:meth:`load_reading`, ``Measurement.load_force``),
    from a generator of its own so that the position and pressure readings stay the same
    numbers whatever it is; 0 (the default) leaves the reading exact; NaN (no load cell) stays
    NaN.
    """

    def __init__(self, section):   # the ``sensors`` section (every key given: the schema's defaults)
        self.ideal = bool(section["ideal"])
        self.res = float(section["position_resolution"])
        self.noise = float(section["pressure_noise"])
        self.rng = random.Random(section["seed"])
        self._random = self.rng.random
        self.y_off = float(section["position_offset"])
        self.p_off = float(section["pressure_offset"])
        self.offsets = self.y_off != 0.0 or self.p_off != 0.0
        self.load_noise = float(section["load_force_noise"])
        self.load_rng = random.Random(f"load cell {section['seed']}")

    def load_reading(self, force):
        """The load cell's reading of ``force`` (N): with its noise, if any."""
        s = self.load_noise
        if s > 0.0 and force == force:
            return force + self.load_rng.gauss(0.0, s)
        return force

    def sample(self, plant, seq):
        if self.offsets:
            return self._offset(self._sample(plant, seq))
        return self._sample(plant, seq)

    def _offset(self, m):
        """The offsets on a reading (the quantiser sees the offset position)."""
        y = m.true_position + self.y_off
        if self.ideal:
            m.position = y
        else:
            res = self.res
            m.position = _quantised(y, res) if res > 0.0 and y == y else y
        m.p_P = m.p_P + self.p_off
        m.p_N = m.p_N + self.p_off
        return m

    def _sample(self, plant, seq):
        y = plant.y
        if self.ideal:
            return Measurement(plant.t, seq, y, plant.p_P, plant.p_N, plant.v, plant.acceleration(), y)
        res = self.res
        yq = _quantised(y, res) if res > 0.0 and y == y else y
        s = self.noise
        if s > 0.0:
            rng = self.rng
            if rng.gauss_next is None:
                # the two rng.gauss(0.0, s) draws written out: random.Random.gauss makes both
                # numbers of one Box-Muller pair from two random() calls; same operations
                # (mu + z*sigma with mu = 0.0 adds nothing to a pressure), same sequence
                rnd = self._random
                x2pi = rnd() * _TWOPI
                g2rad = _sqrt(-2.0 * _log(1.0 - rnd()))
                pP = plant.p_P + _cos(x2pi) * g2rad * s
                pN = plant.p_N + _sin(x2pi) * g2rad * s
            else:  # someone drew an odd number of values from rng: keep its pairing
                pP = plant.p_P + rng.gauss(0.0, s)
                pN = plant.p_N + rng.gauss(0.0, s)
        else:
            pP, pN = plant.p_P, plant.p_N
        return Measurement(plant.t, seq, yq, pP, pN, _NAN, _NAN, y)

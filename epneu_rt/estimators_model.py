"""More state estimators behind the same interface (``reset(m)``, ``step(m, dt) -> (y, v, a)``),
studied in docs/output_feedback.md.

* :class:`FilteringDifferentiator` - Levant & Livne's filtering differentiator
  (differentiation order 2, filtering order 1): the Levant differentiator run on the
  integral of the sampling error, so quantisation/noise is averaged before it is
  differentiated.
* :class:`PressureAcceleration` - velocity from the Levant differentiator, acceleration
  rebuilt from the measured pressures, a = (S (p_P - p_N) - b_v v - F_hat)/M, with a slow
  estimate F_hat of the external force (first-order filter of the force balance, fed by
  the differentiator's acceleration).
The model-based estimator chosen for use (the pneumatic force as a Kalman state) is
:class:`epneu_rt.kalman.KalmanEstimator` (``controller.estimator: kalman``).
"""
from __future__ import annotations

import math

from .config import controller_plant
from .errors import DesignError
from .estimators import LevantDifferentiator


def _sgn(e):
    return 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)


class FilteringDifferentiator:
    """Levant & Livne (2020) filtering differentiator, n = 2, n_f = 1 (gains 3, 4.16, 3.06, 1.1).

    With w the integral of (z0 - f) (the filtering state)::

        w+  = w  + tau (-3    L^(1/4) |w|^(3/4) sign w + z0 - f)
        z0+ = z0 + tau (-4.16 L^(1/2) |w|^(1/2) sign w) + tau z1 + tau^2/2 z2
        z1+ = z1 + tau (-3.06 L^(3/4) |w|^(1/4) sign w) + tau z2
        z2+ = z2 - tau 1.1 L sign w
    """

    name = "levant_filtering"
    LAMBDA = (3.0, 4.16, 3.06, 1.1)

    def __init__(self, L: float):
        if not L > 0:
            raise DesignError(f"differentiator L must be > 0, got {L!r}")
        self.L = float(L)
        lam = self.LAMBDA
        self._c = (lam[0] * L ** 0.25, lam[1] * L ** 0.5, lam[2] * L ** 0.75, lam[3] * L)
        self.w = self.z0 = self.z1 = self.z2 = 0.0

    def reset(self, m) -> None:
        self.w = 0.0
        self.z0 = m.position
        self.z1 = 0.0 if math.isnan(m.velocity) else m.velocity
        self.z2 = 0.0 if math.isnan(m.acceleration) else m.acceleration

    def step(self, m, dt):
        w, z0, z1, z2 = self.w, self.z0, self.z1, self.z2
        aw = abs(w)
        s = _sgn(w)
        c = self._c
        self.w = w + dt * (-c[0] * aw ** 0.75 * s + z0 - m.position)
        self.z0 = z0 - dt * c[1] * aw ** 0.5 * s + dt * z1 + 0.5 * dt * dt * z2
        self.z1 = z1 - dt * c[2] * aw ** 0.25 * s + dt * z2
        self.z2 = z2 - dt * c[3] * s
        return z0, z1, z2


class PressureAcceleration:
    """y, v from a Levant differentiator; a = (S dp - b_v v - F_hat)/M with a slow F_hat.

    F_hat follows the force balance S dp - b_v v - M a_lev (a_lev: the differentiator's
    acceleration) through a first-order filter of time constant ``force_tau`` (s).
    ``pressure_tau`` (s, 0 = raw) low-passes dp in the returned acceleration.
    """

    name = "pressure_acceleration"

    def __init__(self, cfg: dict, L: float | None = None, force_tau: float = 0.5, pressure_tau: float = 0.0):
        plant = controller_plant(cfg)
        self.M, self.bv, self.S = plant["mass"], plant["friction"], plant["area"]
        self.diff = LevantDifferentiator(cfg["controller"]["differentiator"]["L"] if L is None else L)
        if not force_tau > 0 or pressure_tau < 0:
            raise DesignError("force_tau must be > 0 and pressure_tau >= 0")
        self.force_tau, self.pressure_tau = float(force_tau), float(pressure_tau)
        self.F = 0.0
        self.dp_f = 0.0

    def reset(self, m) -> None:
        self.diff.reset(m)
        self.dp_f = m.p_P - m.p_N
        self.F = self.S * self.dp_f
        self.force = self.F

    def step(self, m, dt):
        y, v, a_lev = self.diff.step(m, dt)
        dp = m.p_P - m.p_N
        if self.pressure_tau > 0.0:
            self.dp_f += (dp - self.dp_f) * (dt / (self.pressure_tau + dt))
            dp = self.dp_f
        S, bv, M = self.S, self.bv, self.M
        self.F += (S * dp - bv * v - M * a_lev - self.F) * (dt / (self.force_tau + dt))
        self.force = self.F
        return y, v, (S * dp - bv * v - self.F) / M

"""Study-only estimator (docs/output_feedback.md), not part of the installed package.

* :class:`PressureAcceleration` - velocity from the Levant differentiator, acceleration
  rebuilt from the measured pressures, a = (S (p_P - p_N) - b_v v - F_hat)/M, with a slow
  estimate F_hat of the external force (first-order filter of the force balance, fed by
  the differentiator's acceleration).
The model-based estimator chosen for use (the pneumatic force as a Kalman state) is
:class:`epneu_rt.kalman.KalmanEstimator` (``controller.estimator: kalman``).
"""
from __future__ import annotations

import math

from epneu_rt.config import controller_plant
from epneu_rt.control.estimators import LevantDifferentiator
from epneu_rt.errors import DesignError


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

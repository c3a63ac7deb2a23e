"""Levant & Livne's filtering differentiator (``controller.estimator: levant_filtering``).

Differentiation order 2, filtering order 1: the Levant differentiator run on the integral
of the sampling error, so that quantisation and noise are averaged before they are
differentiated. Studied in docs/output_feedback.md; same interface as the other estimators
(``reset(m)``, ``step(m, dt) -> (y, v, a)``).
"""
from __future__ import annotations

import math

from ..errors import DesignError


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

    def resync(self, m) -> None:
        """After a gap in the samples: restart the filtering state at the measured position,
        hold the derivatives."""
        self.w = 0.0
        self.z0 = m.position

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

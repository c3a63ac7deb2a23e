"""Estimators: state estimation from the measurement, and the disturbance observer.

State estimators share one small interface so the controller does not care
which is configured::

    est.reset(m)             # at arming, from the first measurement
    y, v, a = est.step(m, dt)  # position, velocity, acceleration estimates

* :class:`ExactStates` - takes v and a from the measurement (a simulated ideal
  sensor); refuses measurements that do not carry them.
* :class:`LevantDifferentiator` - Levant's 2nd-order robust exact
  differentiator on the position, with the homogeneity-respecting
  discretisation of Livne & Levant (2014).

:class:`SuperTwistingObserver` is the disturbance observer of eqs. (8)-(13),
with the corrected sign of erratum 2 and an implicit (backward-Euler) step.
"""
from __future__ import annotations

import math
import warnings

import cython

from ..errors import DesignError

if cython.compiled:  # C's libm sqrt, the function Python's math.sqrt calls
    from cython.cimports.libc.math import sqrt as _sqrt
else:
    from math import sqrt as _sqrt


class ExactStates:
    """y, v, a straight from the measurement (``sensors.ideal: true`` in simulation)."""

    name = "exact"

    def reset(self, m) -> None:
        if math.isnan(m.velocity) or math.isnan(m.acceleration):
            raise DesignError("controller.estimator 'exact' needs measured velocity and acceleration "
                              "(only the sim backend with sensors.ideal: true provides them)")

    def step(self, m, dt):
        return m.position, m.velocity, m.acceleration

    def resync(self, m) -> None:
        """After a gap in the samples: nothing to do (no memory)."""


class LevantDifferentiator:
    """Second-order Levant differentiator on the position.

    With e = z0 - f (Livne & Levant 2014, discretisation that keeps the
    homogeneity, so the accuracy is mu_i L tau^(3-i) without noise)::

        z0+ = z0 - 2    tau L^(1/3) |e|^(2/3) sign e + tau z1 + tau^2/2 z2
        z1+ = z1 - 2.12 tau L^(2/3) |e|^(1/3) sign e + tau z2
        z2+ = z2 - 1.1  tau L sign e

    ``L`` (m/s^3) bounds |y'''|. With noise of amplitude eps the error scales
    with max(tau, (eps/L)^(1/3)).
    """

    name = "levant"
    LAMBDA = (2.0, 2.12, 1.1)

    def __init__(self, L: float):
        if not L > 0:
            raise DesignError(f"differentiator L must be > 0, got {L!r}")
        self.L = float(L)
        self._l0 = self.LAMBDA[0] * self.L ** (1.0 / 3.0)
        self._l1 = self.LAMBDA[1] * self.L ** (2.0 / 3.0)
        self._l2 = self.LAMBDA[2] * self.L
        self.z0 = self.z1 = self.z2 = 0.0

    def reset(self, m) -> None:
        self.z0 = m.position
        self.z1 = 0.0 if math.isnan(m.velocity) else m.velocity
        self.z2 = 0.0 if math.isnan(m.acceleration) else m.acceleration

    def resync(self, m) -> None:
        """After a gap in the samples: jump to the measured position, hold the derivatives
        (integrating the whole gap in one step would throw them far off)."""
        self.z0 = m.position

    def step(self, m, dt):
        """Return the estimates at this sample's time t_k and advance them to t_k + dt.

        (z at t_k was predicted from samples up to t_k - dt; the newest sample
        corrects the prediction for t_k + dt, as in the discrete scheme.)
        """
        z0, z1, z2 = self.z0, self.z1, self.z2
        e = z0 - m.position
        ae = abs(e)
        s = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
        self.z0 = z0 - dt * self._l0 * ae ** (2.0 / 3.0) * s + dt * z1 + 0.5 * dt * dt * z2
        self.z1 = z1 - dt * self._l1 * ae ** (1.0 / 3.0) * s + dt * z2
        self.z2 = z2 - dt * self._l2 * s
        return z0, z1, z2


def make_estimator(kind, params, bench, period, sensors_ideal):
    """The state estimator named by ``controller.estimator`` (``auto``: exact states when
    the sensors provide them (``sensors_ideal``), else the Levant differentiator).
    ``params``: the ``controller`` section (:mod:`.params`); ``bench``: the controller's
    :class:`~.model.BenchParams`; ``period``: the loop's, s."""
    if kind == "auto":
        kind = "exact" if sensors_ideal else "levant"
    if kind == "exact":
        return ExactStates()
    if kind == "levant_filtering":
        from .filtering import FilteringDifferentiator  # Levant & Livne 2020, n=2, n_f=1

        return FilteringDifferentiator(params.differentiator.L)
    if kind == "kalman":
        from .kalman import KalmanEstimator  # model-based, uses y, p_P, p_N

        return KalmanEstimator.from_params(bench, params.kalman, period)
    return LevantDifferentiator(params.differentiator.L)


def gain_condition(k1: float, k2: float, rho: float) -> list[str]:
    """Problems with gain condition (13): k2 > rho, k1 > 1.41 sqrt(k2 + rho)."""
    problems = []
    if not k2 > rho:
        problems.append(f"k2 = {k2:g} must exceed rho = {rho:g}")
    bound = 1.41 * math.sqrt(max(k2 + rho, 0.0))
    if not k1 > bound:
        problems.append(f"k1 = {k1:g} must exceed 1.41*sqrt(k2 + rho) = {bound:.4g}")
    return problems


class GainConditionWarning(UserWarning):
    """Gain condition (13) does not hold for the declared disturbance bound rho."""


class SuperTwistingObserver:
    """Super-twisting disturbance observer, eqs. (8)-(13), erratum 2 applied.

    s = G x, d(s_hat)/dt = G A x + G B u_bar + z, e = s - s_hat, and (corrected)::

        z = k1 |e|^(1/2) sign e + nu1,   d(nu1)/dt = +k2 sign e

    so that de/dt = -k1|e|^(1/2) sign e + nu, dnu/dt = -k2 sign e + G B dDelta/dt
    (eq. 12 as printed) and z -> G B Delta. The output is the estimate
    Delta_hat = z / (G B); the controller applies u_d = -Delta_hat (eq. 15).

    Every parameter is given (``controller.observer``'s defaults are the schema's); ``rho``
    None: no declared bound, condition (13) not checked.

    Implicit step (``discretisation='implicit'``): with the prediction
    error xi = s_k - [s_hat + tau (G A x + G B u_bar + nu1)], e_k solves
    e + tau k1 |e|^(1/2) sign e + tau^2 k2 sign e = xi: e = 0 when
    |xi| <= tau^2 k2 (then sign e is the set-valued xi/(tau^2 k2)), otherwise
    sqrt|e| = (-tau k1 + sqrt(tau^2 k1^2 + 4(|xi| - tau^2 k2)))/2. This has no
    discretisation chattering, which explicit Euler has at (k1 tau)^2 scale.
    """

    def __init__(self, k1: float, k2: float, G, rho: float | None, discretisation: str):
        G = tuple(float(g) for g in G)
        if len(G) != 3:
            raise DesignError(f"observer G must have 3 entries, got {G!r}")
        self.GB = G[2]  # B = [0 0 1]'
        if self.GB == 0.0:
            raise DesignError("observer G must satisfy G B != 0 (its third entry is zero)")
        if k1 < 0 or k2 < 0:
            raise DesignError("observer gains k1, k2 must be >= 0")
        self.k1, self.k2, self.G = float(k1), float(k2), G
        self.GA = (0.0, G[0], G[1])  # G A for the integrator chain
        self.implicit = discretisation == "implicit"
        self.problems = gain_condition(k1, k2, rho) if rho is not None else []
        if self.problems:
            warnings.warn("observer gain condition (13) does not hold: " + "; ".join(self.problems)
                          + " (the estimate may lose the disturbance)", GainConditionWarning, stacklevel=2)
        self.reset((0.0, 0.0, 0.0))

    def reset(self, x0) -> None:
        g = self.G
        self.s_hat = g[0] * x0[0] + g[1] * x0[1] + g[2] * x0[2]  # s_hat(0) = s(0), e(0) = 0
        self.nu1 = 0.0
        self.z = 0.0
        self._x_prev = tuple(x0)

    def resync(self, x) -> None:
        """After a gap in the samples: s_hat = s (no stale prediction error), the disturbance
        estimate (nu1, z) held."""
        g = self.G
        self.s_hat = g[0] * x[0] + g[1] * x[1] + g[2] * x[2]
        self._x_prev = tuple(x)

    def step(self, x, ubar_applied, dt):
        """Advance one sample with the state x_k and the u_bar applied over the last interval.

        Returns Delta_hat = z_k / (G B), in m/s^3.
        """
        x0, x1, x2 = x
        g0, g1, g2 = self.G
        _, ga1, ga2 = self.GA
        _, xp1, xp2 = self._x_prev
        s = g0 * x0 + g1 * x1 + g2 * x2
        gax = 0.5 * (ga1 * (x1 + xp1) + ga2 * (x2 + xp2))  # trapezoid over the interval
        self._x_prev = (x0, x1, x2)
        k1, k2 = self.k1, self.k2
        if self.implicit:
            nu1 = self.nu1
            xi = s - (self.s_hat + dt * (gax + self.GB * ubar_applied + nu1))
            lim = dt * dt * k2
            axi = abs(xi)
            if axi <= lim:
                e = 0.0
                sgn = xi / lim if lim > 0.0 else 0.0
                root = 0.0
            else:
                a = dt * k1
                root = 0.5 * (-a + _sqrt(a * a + 4.0 * (axi - lim)))
                sgn = 1.0 if xi > 0.0 else -1.0
                e = sgn * root * root
            nu1 += dt * k2 * sgn
            self.nu1 = nu1
            z = self.z = k1 * root * sgn + nu1
            self.s_hat = s - e
            return z / self.GB
        else:
            self.s_hat += dt * (gax + self.GB * ubar_applied + self.z)
            e = s - self.s_hat
            sgn = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
            self.nu1 += dt * k2 * sgn
            self.z = k1 * _sqrt(abs(e)) * sgn + self.nu1
        return self.z / self.GB

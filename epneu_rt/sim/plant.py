"""The simulated plant: eq. (1) integrated in simulated time, and the external force.

Part of the simulated world (:mod:`epneu_rt.sim.world`) that the ``sim`` HAL backend,
the bench emulator and :func:`epneu_rt.simulate.simulate` run.

Integrator: classical RK4 on eq. (1) with ``sim.substeps`` equal sub-steps per
loop period, zero-order hold on u and the external force evaluated at each
RK stage. The mechanical mode of the bench (pneumatic spring, about 145 rad/s)
is the fastest dynamics; at 1 ms / 4 sub-steps omega*h = 0.036 and RK4's
error is far below the 1 um position quantum (tests/test_plant.py measures it
against 64 sub-steps). Hard end stops at +-plant.stroke: position clamped,
velocity into the stop zeroed. Chamber pressures are kept between
plant.exhaust_pressure and plant.supply_pressure, where the flow polynomials
hold (outside, a 5th-order fit extrapolates to nonsense).
"""
from __future__ import annotations

import math

import cython


if cython.compiled:  # C's libm, the same functions Python's math module calls
    from cython.cimports.libc.math import cos as _cos, log as _log, sin as _sin, sqrt as _sqrt
else:
    from math import cos as _cos, log as _log, sin as _sin, sqrt as _sqrt

from ..control.model import BenchModel, BenchParams

_NAN = math.nan


class Disturbance:
    """Sum of external-force terms F_ext(t) (N) and their rate (N/s).

    Kinds: ``sine`` (amplitude, omega, phase), ``step`` (amplitude, at; the
    rate's impulse at the step is not represented), ``constant`` (amplitude).

    ``force`` takes a short path for the common shapes (nothing, a constant, one
    sine plus a constant): the same floating-point operations in the same order as
    the general sum, without its loops.
    """

    def __init__(self, terms: list[dict]):
        self.sines = [(t["amplitude"], t["omega"], t["phase"]) for t in terms if t["kind"] == "sine"]
        self.steps = [(t["amplitude"], t["at"]) for t in terms if t["kind"] == "step"]
        self.const = float(sum(t["amplitude"] for t in terms if t["kind"] == "constant"))
        # 0: constant only; 1: one sine plus the constant; 2: the general sum
        self._shape = 2 if self.steps or len(self.sines) > 1 else len(self.sines)
        a, w, ph = self.sines[0] if self._shape == 1 else (0.0, 0.0, 0.0)
        self._a, self._w, self._ph = float(a), float(w), float(ph)

    def force(self, t):
        shape = self._shape
        if shape == 0:
            return self.const
        if shape == 1:
            return self.const + self._a * _sin(self._w * t + self._ph)
        f = self.const
        for a, w, ph in self.sines:
            f += a * _sin(w * t + ph)
        for a, at in self.steps:
            if t >= at:
                f += a
        return f

    def rate(self, t):
        r = 0.0
        for a, w, ph in self.sines:
            r += a * w * _cos(w * t + ph)
        return r


class Plant:
    """Eq. (1) integrated in simulated time. State: y, v, p_P, p_N at time t."""

    def __init__(self, params: BenchParams, disturbance: Disturbance, substeps: int = 4):
        self.model = BenchModel(params)
        self.disturbance = disturbance
        self.substeps = int(substeps)
        self.stroke = params.stroke
        self.p_supply = params.supply_pressure
        self.p_exhaust = params.exhaust_pressure
        m = self.model
        p = params
        # eq. (1)'s constants and polynomial coefficients, in the order advance() unpacks them
        self._c = (m.V0, m.S, m.krT, m.S_over_rT, m.bv, m.M, *map(float, p.phi))
        self._psi_pos = (*map(float, p.psi_plus), *map(float, p.psi_minus))   # u >= 0: psi+(p_P), psi-(p_N)
        self._psi_neg = (*map(float, p.psi_minus), *map(float, p.psi_plus))   # u < 0:  psi-(p_P), psi+(p_N)
        self._F_t = _NAN      # F_ext at the end of the last sub-step, reused at the next start
        self._F_val = 0.0
        self.reset()

    def reset(self, y: float = 0.0, v: float = 0.0, p_P: float | None = None, p_N: float | None = None) -> None:
        """Default: y = 0, v = 0, both pressures at the u = 0 equilibrium of phi."""
        p_eq = self.model.equilibrium_pressure() if p_P is None or p_N is None else None
        self.t = 0.0
        self.y, self.v = float(y), float(v)
        self.p_P = float(p_P) if p_P is not None else p_eq
        self.p_N = float(p_N) if p_N is not None else p_eq
        self.at_stop = False

    def acceleration(self) -> float:
        return self.model.acceleration(self.v, self.p_P, self.p_N, self.force_now())

    def advance(self, duration, u):
        """Integrate over ``duration`` seconds with u held constant (ZOH).

        Hot path: eq. (1) (``BenchModel.derivatives``) and the Horner
        polynomials are written out here, with the same floating-point
        operations in the same order as the model's methods, so the result is
        bit-identical to RK4 over ``BenchModel.derivatives``; F_ext at the end
        of a sub-step is reused at the start of the next one (same t).
        """
        if duration <= 0.0:
            return
        n = self.substeps
        h = duration / n
        hh = 0.5 * h
        h6 = h / 6.0
        dist = self.disturbance
        (V0, S, krT, SrT, bv, M, a0, a1, a2, a3, a4, a5) = self._c
        # psi(p_P, sign u) and psi(p_N, -sign u): fixed over the interval (ZOH)
        b0, b1, b2, b3, b4, b5, c0, c1, c2, c3, c4, c5 = self._psi_pos if u >= 0.0 else self._psi_neg
        y, v, pP, pN, t = self.y, self.v, self.p_P, self.p_N, self.t
        stroke = self.stroke
        p_lo, p_hi = self.p_exhaust, self.p_supply
        Fa = self._F_val if t == self._F_t else dist.force(t)
        for _ in range(n):
            Fm = dist.force(t + hh)
            Fb = dist.force(t + h)
            # k1 at (y, v, pP, pN)
            V_P = V0 + S * y
            V_N = V0 - S * y
            k1y = v
            k1P = krT / V_P * (((((a0 * pP + a1) * pP + a2) * pP + a3) * pP + a4) * pP + a5
                               + (((((b0 * pP + b1) * pP + b2) * pP + b3) * pP + b4) * pP + b5) * u
                               - SrT * pP * v)
            k1N = krT / V_N * (((((a0 * pN + a1) * pN + a2) * pN + a3) * pN + a4) * pN + a5
                               - (((((c0 * pN + c1) * pN + c2) * pN + c3) * pN + c4) * pN + c5) * u
                               + SrT * pN * v)
            k1v = (S * (pP - pN) - bv * v - Fa) / M
            # k2 at the midpoint with k1
            y2 = y + hh * k1y
            v2 = v + hh * k1v
            P2 = pP + hh * k1P
            N2 = pN + hh * k1N
            V_P = V0 + S * y2
            V_N = V0 - S * y2
            k2y = v2
            k2P = krT / V_P * (((((a0 * P2 + a1) * P2 + a2) * P2 + a3) * P2 + a4) * P2 + a5
                               + (((((b0 * P2 + b1) * P2 + b2) * P2 + b3) * P2 + b4) * P2 + b5) * u
                               - SrT * P2 * v2)
            k2N = krT / V_N * (((((a0 * N2 + a1) * N2 + a2) * N2 + a3) * N2 + a4) * N2 + a5
                               - (((((c0 * N2 + c1) * N2 + c2) * N2 + c3) * N2 + c4) * N2 + c5) * u
                               + SrT * N2 * v2)
            k2v = (S * (P2 - N2) - bv * v2 - Fm) / M
            # k3 at the midpoint with k2
            y3 = y + hh * k2y
            v3 = v + hh * k2v
            P3 = pP + hh * k2P
            N3 = pN + hh * k2N
            V_P = V0 + S * y3
            V_N = V0 - S * y3
            k3y = v3
            k3P = krT / V_P * (((((a0 * P3 + a1) * P3 + a2) * P3 + a3) * P3 + a4) * P3 + a5
                               + (((((b0 * P3 + b1) * P3 + b2) * P3 + b3) * P3 + b4) * P3 + b5) * u
                               - SrT * P3 * v3)
            k3N = krT / V_N * (((((a0 * N3 + a1) * N3 + a2) * N3 + a3) * N3 + a4) * N3 + a5
                               - (((((c0 * N3 + c1) * N3 + c2) * N3 + c3) * N3 + c4) * N3 + c5) * u
                               + SrT * N3 * v3)
            k3v = (S * (P3 - N3) - bv * v3 - Fm) / M
            # k4 at the end with k3
            y4 = y + h * k3y
            v4 = v + h * k3v
            P4 = pP + h * k3P
            N4 = pN + h * k3N
            V_P = V0 + S * y4
            V_N = V0 - S * y4
            k4P = krT / V_P * (((((a0 * P4 + a1) * P4 + a2) * P4 + a3) * P4 + a4) * P4 + a5
                               + (((((b0 * P4 + b1) * P4 + b2) * P4 + b3) * P4 + b4) * P4 + b5) * u
                               - SrT * P4 * v4)
            k4N = krT / V_N * (((((a0 * N4 + a1) * N4 + a2) * N4 + a3) * N4 + a4) * N4 + a5
                               - (((((c0 * N4 + c1) * N4 + c2) * N4 + c3) * N4 + c4) * N4 + c5) * u
                               + SrT * N4 * v4)
            k4v = (S * (P4 - N4) - bv * v4 - Fb) / M
            y += h6 * (k1y + 2.0 * (k2y + k3y) + v4)
            v += h6 * (k1v + 2.0 * (k2v + k3v) + k4v)
            pP += h6 * (k1P + 2.0 * (k2P + k3P) + k4P)
            pN += h6 * (k1N + 2.0 * (k2N + k3N) + k4N)
            t += h
            Fa = Fb
            if y > stroke:
                y, v = stroke, min(v, 0.0)
                self.at_stop = True
            elif y < -stroke:
                y, v = -stroke, max(v, 0.0)
                self.at_stop = True
            # the chambers cannot leave [exhaust, supply] (the flow polynomials hold only there)
            if pP > p_hi:
                pP = p_hi
            elif pP < p_lo:
                pP = p_lo
            if pN > p_hi:
                pN = p_hi
            elif pN < p_lo:
                pN = p_lo
        self._F_t, self._F_val = t, Fa
        self.y, self.v, self.p_P, self.p_N, self.t = y, v, pP, pN, t

    def force_now(self):
        """F_ext at the plant's time (cached from the last sub-step when it ended there)."""
        t = self.t
        return self._F_val if t == self._F_t else self.disturbance.force(t)

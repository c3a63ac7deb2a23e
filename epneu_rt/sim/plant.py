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

Over 500 lines, for a reason: one job, the plant's motion. The ideal plant of eq. (1) and the
twin's (stick/slip friction with its events located inside a step, the spool, the effects)
share the state and the RK4 step: ``TwinPlant`` overrides ``Plant`` stage by stage, and the two
read best side by side; the disturbance they integrate is the 60 lines above them.
"""
from __future__ import annotations

import math

import cython


if cython.compiled:  # C's libm, the same functions Python's math module calls
    from cython.cimports.libc.math import cos as _cos, exp as _exp, log as _log, sin as _sin, sqrt as _sqrt
else:
    from math import cos as _cos, exp as _exp, log as _log, sin as _sin, sqrt as _sqrt

from ..control.model import BenchModel, BenchParams

_NAN = math.nan


class Disturbance:
    """Sum of external-force terms F_ext(t) (N) and their rate (N/s).

    Kinds: ``sine`` (amplitude, omega, phase), ``step`` (amplitude, at; the
    rate's impulse at the step is not represented), ``constant`` (amplitude).

    ``force`` takes a short path for the common shapes (nothing, a constant, one
    sine plus a constant): the same floating-point operations in the same order as
    the general sum, without its loops.

    :meth:`set_ramp` turns it into one period's piece of a force computed elsewhere (the
    twin's perturbation actuator, epneu_rt/sim/load.py): linear from f0 at t0 to f1 at
    t0 + duration.
    """

    def __init__(self, terms):   # a sequence of mappings (the disturbance section)
        self.sines = [(t["amplitude"], t["omega"], t["phase"]) for t in terms if t["kind"] == "sine"]
        self.steps = [(t["amplitude"], t["at"]) for t in terms if t["kind"] == "step"]
        self.const = float(sum(t["amplitude"] for t in terms if t["kind"] == "constant"))
        # 0: constant only; 1: one sine plus the constant; 2: the general sum
        self._shape = 2 if self.steps or len(self.sines) > 1 else len(self.sines)
        a, w, ph = self.sines[0] if self._shape == 1 else (0.0, 0.0, 0.0)
        self._a, self._w, self._ph = float(a), float(w), float(ph)
        self._r0 = self._rk = self._rt0 = 0.0

    def set_ramp(self, t0, duration, f0, f1):
        """From now on F_ext(t) = f0 + (f1 - f0) (t - t0) / duration (the terms are dropped)."""
        self._shape = 3
        self._r0 = f0
        self._rt0 = t0
        self._rk = (f1 - f0) / duration if duration > 0.0 else 0.0

    def force(self, t):
        shape = self._shape
        if shape == 0:
            return self.const
        if shape == 3:
            return self._r0 + self._rk * (t - self._rt0)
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
        if self._shape == 3:
            return self._rk
        r = 0.0
        for a, w, ph in self.sines:
            r += a * w * _cos(w * t + ph)
        return r


class Plant:
    """Eq. (1) integrated in simulated time. State: y, v, p_P, p_N at time t."""

    def __init__(self, params: BenchParams, disturbance: Disturbance, substeps: int):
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


_MAX_EVENTS = 8       # stick/slip switches located within one sub-step, at most
_ROOT_ITER = 60       # Illinois iterations per located event, at most


class TwinPlant(Plant):
    """Eq. (1) with the bench's non-idealities (the "bench twin"; docs/bench_twin.md).

    ``fx``: a :class:`epneu_rt.sim.effects.PlantEffects` (read once here). On top of
    :class:`Plant`:

    * valve: the command plus the null offset drives a second-order spool
      (``bandwidth_hz`` > 0, ``damping``; state ``x_s`` in V, rate ``x_sd``), whose
      position passes a symmetric dead band (``dead_zone``, V) and is scaled by
      ``flow_scale`` into the ``psi * u`` term; psi(+) or psi(-) is chosen at each RK stage
      by the sign of that effective opening.
    * friction: Coulomb ``coulomb_friction`` with a Stribeck peak ``static_friction`` at
      v = 0 (Gaussian decay over ``stribeck_velocity``), on top of eq. (1)'s viscous b_v,
      integrated as a stick/slip state machine, not as sign(v) inside RK4. While slipping
      the direction is fixed over a step; a step whose end velocity has crossed zero is cut
      at the crossing (Illinois regula falsi on the RK4 step length), where the carriage
      sticks if |S (p_P - p_N) - F_ext| <= static friction, else reverses. While stuck
      v = 0 and y is fixed while the pressures and the spool evolve; a step whose end drive
      force exceeds the breakaway force is cut where it reaches it (same root finder) and
      continued slipping. At an end stop the carriage is held (stuck) until the drive force
      pulls it away.
    * start ``equilibrium``: at rest with S (p_P - p_N) = F_ext(0) and zero net mass flow at
      command 0 (:meth:`equilibrium_pressures`).

    Each RK4 stage evaluates F_ext at its own time, as :class:`Plant` does.
    """

    def __init__(self, params: BenchParams, disturbance: Disturbance, substeps: int, fx):
        self.Fc = float(fx.coulomb_friction)
        self.Fs = max(float(fx.static_friction), self.Fc)     # breakaway: the Stribeck peak
        self.dFs = self.Fs - self.Fc
        self.vs = float(fx.stribeck_velocity)
        self.friction_on = self.Fs > 0.0
        self.wn = 2.0 * math.pi * float(fx.valve_bandwidth_hz)
        self.wn2 = self.wn * self.wn
        self.zw2 = 2.0 * float(fx.valve_damping) * self.wn
        self.dead = float(fx.valve_dead_zone)
        self.u_off = float(fx.valve_offset)
        self.kflow = float(fx.flow_scale)
        self.equilibrium_start = fx.start == "equilibrium"
        m = BenchModel(params)
        self.V0, self.S, self.krT, self.SrT, self.bv, self.M = m.V0, m.S, m.krT, m.S_over_rT, m.bv, m.M
        p = params
        (self.a0, self.a1, self.a2, self.a3, self.a4, self.a5) = map(float, p.phi)
        (self.b0, self.b1, self.b2, self.b3, self.b4, self.b5) = map(float, p.psi_plus)
        (self.c0, self.c1, self.c2, self.c3, self.c4, self.c5) = map(float, p.psi_minus)
        self.stuck = False
        self.direction = 0.0
        self.x_s = self.x_sd = 0.0
        self.c_last = 0.0
        self.events = 0
        self._sgn = 0.0
        self.t_break = self.t_stop = _NAN     # times of the last breakaway, the last stop
        Plant.__init__(self, params, disturbance, substeps)

    # --- state -------------------------------------------------------------------------
    def reset(self, y: float = 0.0, v: float = 0.0, p_P: float | None = None, p_N: float | None = None) -> None:
        if self.equilibrium_start and p_P is None and p_N is None:
            p_P, p_N = self.equilibrium_pressures(y)
        Plant.reset(self, y, v, p_P, p_N)
        self.c_last = self.u_off          # command 0: the spool rests at the null offset
        self.x_s = self.u_off
        self.x_sd = 0.0
        self.events = 0
        self.t_break = self.t_stop = _NAN
        self.stuck = False
        self.direction = 0.0
        if self.friction_on:
            if self.v != 0.0:
                self.direction = 1.0 if self.v > 0.0 else -1.0
            else:
                self._stick_or_slip(self.disturbance.force(self.t))

    def equilibrium_pressures(self, y: float = 0.0) -> tuple:
        """(p_P, p_N) at rest at ``y`` under F_ext(0).

        S (p_P - p_N) = F_ext(0) (eq. (1)'s sign: M dv/dt = S (p_P - p_N) - b_v v - F_ext),
        and zero net mass flow into the two chambers at command 0,
        phi(p_P) + psi u0 + phi(p_N) - psi u0 = 0 (u0: the valve's opening at command 0,
        from the null offset), solved for the mean pressure by bisection. phi has a single
        root (5.02 bar), so both chambers cannot be stationary under a load; with no root
        of the net flow within the pressure bounds the mean is that u = 0 pressure.
        """
        d = 0.5 * self.disturbance.force(0.0) / self.S
        p_eq = self.model.equilibrium_pressure()
        u0 = self._opening(self.u_off)
        lo, hi = self.p_exhaust + abs(d), self.p_supply - abs(d)
        if (d == 0.0 and u0 == 0.0) or lo >= hi:
            pm = p_eq
        else:
            flo, fhi = self._net_flow(lo, d, u0), self._net_flow(hi, d, u0)
            if flo * fhi > 0.0:
                pm = p_eq
            else:
                for _ in range(200):
                    mid = 0.5 * (lo + hi)
                    fm = self._net_flow(mid, d, u0)
                    if fm == 0.0 or hi - lo < 1e-9:
                        break
                    if (fm > 0.0) == (flo > 0.0):
                        lo, flo = mid, fm
                    else:
                        hi = mid
                pm = 0.5 * (lo + hi)
        pP = min(max(pm + d, self.p_exhaust), self.p_supply)
        pN = min(max(pm - d, self.p_exhaust), self.p_supply)
        return pP, pN

    def _net_flow(self, pm, d, ue):
        """Mass flow into P plus into N (kg/s) at rest, pressures pm +- d, opening ue."""
        P, N = pm + d, pm - d
        phP = ((((self.a0 * P + self.a1) * P + self.a2) * P + self.a3) * P + self.a4) * P + self.a5
        phN = ((((self.a0 * N + self.a1) * N + self.a2) * N + self.a3) * N + self.a4) * N + self.a5
        if ue >= 0.0:
            psP = ((((self.b0 * P + self.b1) * P + self.b2) * P + self.b3) * P + self.b4) * P + self.b5
            psN = ((((self.c0 * N + self.c1) * N + self.c2) * N + self.c3) * N + self.c4) * N + self.c5
        else:
            psP = ((((self.c0 * P + self.c1) * P + self.c2) * P + self.c3) * P + self.c4) * P + self.c5
            psN = ((((self.b0 * N + self.b1) * N + self.b2) * N + self.b3) * N + self.b4) * N + self.b5
        return phP + psP * ue + phN - psN * ue

    def _opening(self, x):
        """Effective valve opening (V on the polynomials' scale) at spool position x (V)."""
        dz = self.dead
        if x > dz:
            return (x - dz) * self.kflow
        if x < -dz:
            return (x + dz) * self.kflow
        return 0.0

    def drive_force(self, F):
        """S (p_P - p_N) - F_ext: the net force on the carriage at rest, before friction."""
        return self.S * (self.p_P - self.p_N) - F

    def _stick_or_slip(self, F):
        """At v = 0: stick if the drive force is within the breakaway force (or pushes into
        the end stop the carriage rests on), else slip in its direction."""
        D = self.S * (self.p_P - self.p_N) - F
        s = 1.0 if D > 0.0 else -1.0
        blocked = (self.y >= self.stroke and s > 0.0) or (self.y <= -self.stroke and s < 0.0)
        if s * D <= self.Fs or blocked:
            self.stuck = True
            self.direction = 0.0
            self.v = 0.0
        else:
            self.stuck = False
            self.direction = s

    def friction_force(self, v):
        """Coulomb + Stribeck friction (N) while slipping in the current direction; 0 stuck."""
        if not self.friction_on or self.stuck:
            return 0.0
        r = v / self.vs
        return self.direction * (self.Fc + self.dFs * _exp(-(r * r)))

    def acceleration(self) -> float:
        if self.stuck:
            return 0.0
        F = self.force_now()
        return (self.S * (self.p_P - self.p_N) - self.bv * self.v - F - self.friction_force(self.v)) / self.M

    def force_now(self):
        return self.disturbance.force(self.t)

    # --- integration -------------------------------------------------------------------
    def _deriv(self, y, v, P, N, xs, xsd, F, c):
        """Eq. (1) with valve and friction at one RK stage; the result in self._d*."""
        if self.wn > 0.0:
            x = xs
            self._dxs = xsd
            self._dxsd = self.wn2 * (c - xs) - self.zw2 * xsd
        else:
            x = c
            self._dxs = 0.0
            self._dxsd = 0.0
        dz = self.dead
        if x > dz:
            ue = (x - dz) * self.kflow
        elif x < -dz:
            ue = (x + dz) * self.kflow
        else:
            ue = 0.0
        if ue >= 0.0:
            psP = ((((self.b0 * P + self.b1) * P + self.b2) * P + self.b3) * P + self.b4) * P + self.b5
            psN = ((((self.c0 * N + self.c1) * N + self.c2) * N + self.c3) * N + self.c4) * N + self.c5
        else:
            psP = ((((self.c0 * P + self.c1) * P + self.c2) * P + self.c3) * P + self.c4) * P + self.c5
            psN = ((((self.b0 * N + self.b1) * N + self.b2) * N + self.b3) * N + self.b4) * N + self.b5
        V0 = self.V0
        S = self.S
        SrT = self.SrT
        self._dP = self.krT / (V0 + S * y) * (((((self.a0 * P + self.a1) * P + self.a2) * P + self.a3) * P
                                               + self.a4) * P + self.a5 + psP * ue - SrT * P * v)
        self._dN = self.krT / (V0 - S * y) * (((((self.a0 * N + self.a1) * N + self.a2) * N + self.a3) * N
                                               + self.a4) * N + self.a5 - psN * ue + SrT * N * v)
        if self.stuck:
            self._dy = 0.0
            self._dv = 0.0
        else:
            Ff = 0.0
            if self.friction_on:
                r = v / self.vs
                Ff = self.direction * (self.Fc + self.dFs * _exp(-(r * r)))
            self._dy = v
            self._dv = (S * (P - N) - self.bv * v - F - Ff) / self.M

    def _rk4(self, tau, c):
        """One RK4 step of length ``tau`` from the current state in the current mode; the end
        state in self._e* (the state itself is not changed)."""
        dist = self.disturbance
        t = self.t
        hh = 0.5 * tau
        h6 = tau / 6.0
        F0 = dist.force(t)
        Fm = dist.force(t + hh)
        F1 = dist.force(t + tau)
        y = self.y
        v = self.v
        P = self.p_P
        N = self.p_N
        xs = self.x_s
        xsd = self.x_sd
        self._deriv(y, v, P, N, xs, xsd, F0, c)
        k1y, k1v, k1P, k1N, k1x, k1xd = self._dy, self._dv, self._dP, self._dN, self._dxs, self._dxsd
        self._deriv(y + hh * k1y, v + hh * k1v, P + hh * k1P, N + hh * k1N, xs + hh * k1x, xsd + hh * k1xd, Fm, c)
        k2y, k2v, k2P, k2N, k2x, k2xd = self._dy, self._dv, self._dP, self._dN, self._dxs, self._dxsd
        self._deriv(y + hh * k2y, v + hh * k2v, P + hh * k2P, N + hh * k2N, xs + hh * k2x, xsd + hh * k2xd, Fm, c)
        k3y, k3v, k3P, k3N, k3x, k3xd = self._dy, self._dv, self._dP, self._dN, self._dxs, self._dxsd
        self._deriv(y + tau * k3y, v + tau * k3v, P + tau * k3P, N + tau * k3N, xs + tau * k3x,
                    xsd + tau * k3xd, F1, c)
        self._ey = y + h6 * (k1y + 2.0 * (k2y + k3y) + self._dy)
        self._ev = v + h6 * (k1v + 2.0 * (k2v + k3v) + self._dv)
        self._eP = P + h6 * (k1P + 2.0 * (k2P + k3P) + self._dP)
        self._eN = N + h6 * (k1N + 2.0 * (k2N + k3N) + self._dN)
        self._ex = xs + h6 * (k1x + 2.0 * (k2x + k3x) + self._dxs)
        self._exd = xsd + h6 * (k1xd + 2.0 * (k2xd + k3xd) + self._dxsd)
        self._eF = F1

    def _event(self, tau, c, kind):
        """The event function at the end of a step of length tau: kind 0, direction * v
        (slipping; zero where it stops); kind 1, sgn * drive force - static friction (stuck;
        zero at breakaway)."""
        self._rk4(tau, c)
        if kind == 0:
            return self.direction * self._ev
        return self._sgn * (self.S * (self._eP - self._eN) - self._eF) - self.Fs

    def _locate(self, tau, c, kind, f0, f1):
        """theta in (0, 1] where the event function changes sign (Illinois regula falsi on the
        step length, to |delta theta| <= 1e-12); leaves the step theta * tau in self._e*."""
        a = 0.0
        fa = f0
        b = 1.0
        fb = f1
        x = 1.0
        x_prev = 2.0
        for _ in range(_ROOT_ITER):
            x = b - fb * (b - a) / (fb - fa)
            if not (0.0 < x <= 1.0):
                x = 0.5 * (a + b)
            fx = self._event(x * tau, c, kind)
            if fx == 0.0 or abs(x - x_prev) <= 1e-12:
                return x
            x_prev = x
            if (fx > 0.0) != (fb > 0.0):
                a = b
                fa = fb
            else:
                fa = 0.5 * fa
            b = x
            fb = fx
        return x

    def _commit(self, tau):
        """Take the step in self._e* (length tau); end stops and pressure bounds."""
        self.y = self._ey
        self.v = self._ev
        self.p_P = self._eP
        self.p_N = self._eN
        self.x_s = self._ex
        self.x_sd = self._exd
        self.t = self.t + tau
        if self.y > self.stroke:
            self.y = self.stroke
            self.at_stop = True
            if self.friction_on:
                self.v = 0.0
                self._stick_or_slip(self._eF)
            elif self.v > 0.0:
                self.v = 0.0
        elif self.y < -self.stroke:
            self.y = -self.stroke
            self.at_stop = True
            if self.friction_on:
                self.v = 0.0
                self._stick_or_slip(self._eF)
            elif self.v < 0.0:
                self.v = 0.0
        p_lo = self.p_exhaust
        p_hi = self.p_supply
        if self.p_P > p_hi:
            self.p_P = p_hi
        elif self.p_P < p_lo:
            self.p_P = p_lo
        if self.p_N > p_hi:
            self.p_N = p_hi
        elif self.p_N < p_lo:
            self.p_N = p_lo

    def _substep(self, h, c):
        """One sub-step of length h, cut at each stick/slip event (at most _MAX_EVENTS)."""
        rem = h
        events = 0
        while rem > 0.0:
            self._rk4(rem, c)
            if not self.friction_on or events >= _MAX_EVENTS:
                self._commit(rem)
                return
            theta = 0.0
            if self.stuck:
                D1 = self.S * (self._eP - self._eN) - self._eF
                s = 1.0 if D1 > 0.0 else -1.0
                blocked = (self.y >= self.stroke and s > 0.0) or (self.y <= -self.stroke and s < 0.0)
                if s * D1 <= self.Fs or blocked:
                    self._commit(rem)
                    return
                # breakaway within the step: cut it where the drive force reaches the static friction
                self._sgn = s
                g0 = s * self.drive_force(self.disturbance.force(self.t)) - self.Fs
                if g0 < 0.0:
                    theta = self._locate(rem, c, 1, g0, s * D1 - self.Fs)
                    self._commit(theta * rem)
                self.t_break = self.t
                self.stuck = False
                self.direction = s
                self.v = 0.0
            else:
                d = self.direction
                if d * self._ev > 0.0:          # still moving the same way: no event
                    self._commit(rem)
                    return
                f0 = d * self.v
                if f0 <= 0.0:
                    # it broke away at the start of this piece but the drive fell back below
                    # the friction before it moved: stuck again
                    self.stuck = True
                    self.direction = 0.0
                    self.v = 0.0
                else:
                    # the velocity reaches zero within the step: cut it there; stick or reverse
                    theta = self._locate(rem, c, 0, f0, d * self._ev)
                    self._commit(theta * rem)
                    self.t_stop = self.t
                    self.v = 0.0
                    self._stick_or_slip(self._eF)
            events += 1
            self.events += 1
            rem = rem - theta * rem

    def advance(self, duration, u):
        """Integrate over ``duration`` s, the command u held (ZOH) at the valve's input."""
        if duration <= 0.0:
            return
        n = self.substeps
        h = duration / n
        c = u + self.u_off
        self.c_last = c
        for _ in range(n):
            self._substep(h, c)

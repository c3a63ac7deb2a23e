"""The bench's physics: eq. (1) of the paper and the jerk-channel terms Psi, Phi, Delta.

Both the controller (its model of the bench) and the plant simulation use this
module; they may be given different parameters to study mismatch. It is
physics, not control: nothing here knows about references or gains, except that
:meth:`BenchModel.psi_phi` takes the reference's third derivative because the
corrected eq. (3) contains it.

Units: SI throughout; pressures in Pa absolute; u in V; phi in kg/s; psi in
kg/(s V). Plain floats on purpose: these run every cycle (and several times per
cycle in the plant integrator), where 4-element numpy arrays cost more than
they save.

Eq. (1)::

    dp_P/dt = krT/V_P(y) [phi(p_P) + psi(p_P, sign u) u - S p_P v/(rT)]
    dp_N/dt = krT/V_N(y) [phi(p_N) - psi(p_N, -sign u) u + S p_N v/(rT)]
    dv/dt   = (S (p_P - p_N) - b_v v - F_ext) / M
    V_P = V0 + S y,  V_N = V0 - S y

Corrected eq. (3) (erratum 1: the left side is the third derivative and Psi
holds -y_ref''' ; erratum 3: Phi depends on sign u)::

    sigma''' = Psi + Phi(sign u) u + Delta
    Psi   = SkrT/M [phi_P/V_P - phi_N/V_N] - S^2 k v/M [p_P/V_P + p_N/V_N]
            - b_v/M^2 [S (p_P - p_N) - b_v v] - y_ref'''
    Phi   = SkrT/M [psi(p_P, s)/V_P + psi(p_N, -s)/V_N],  s = sign u
    Delta = b_v F_ext/M^2 - dF_ext/dt / M
"""
from __future__ import annotations

import math
from dataclasses import dataclass


def _horner(c):
    """A fast closure for a degree-5 polynomial, coefficients highest power first."""
    c0, c1, c2, c3, c4, c5 = (float(x) for x in c)

    def poly(p):
        return ((((c0 * p + c1) * p + c2) * p + c3) * p + c4) * p + c5

    return poly


@dataclass(frozen=True)
class BenchParams:
    """Table I of the paper plus the flow polynomials (defaults: epneu_rt/config.py's schema)."""

    mass: float
    friction: float
    area: float
    half_volume: float
    polytropic: float
    gas_constant: float
    temperature: float
    supply_pressure: float
    exhaust_pressure: float
    stroke: float
    phi: tuple
    psi_plus: tuple
    psi_minus: tuple

    @classmethod
    def from_config(cls, section) -> "BenchParams":
        """From a ``plant``-shaped mapping (other keys there are ignored)."""
        kw = {k: section[k] for k in cls.__dataclass_fields__}
        for k in ("phi", "psi_plus", "psi_minus"):
            kw[k] = tuple(float(x) for x in kw[k])
        return cls(**kw)


def controller_model_section(plant, overrides) -> dict:
    """The plant parameters the controller's model uses: ``plant`` with ``controller.model``'s
    overrides (a controller may be given another mass, friction or flow polynomials, for
    mismatch studies)."""
    return {**plant, **overrides}


class BenchModel:
    """Eq. (1) and the jerk-channel decomposition, for one parameter set."""

    def __init__(self, params: BenchParams):
        self.params = params
        p = params
        self.M = p.mass
        self.bv = p.friction
        self.S = p.area
        self.V0 = p.half_volume
        self.k = p.polytropic
        self.krT = p.polytropic * p.gas_constant * p.temperature
        self.S_over_rT = p.area / (p.gas_constant * p.temperature)
        self.kS = p.polytropic * p.area
        self.phi = _horner(p.phi)
        self.psi_plus = _horner(p.psi_plus)
        self.psi_minus = _horner(p.psi_minus)
        # Psi/Phi constants
        self._SkrT_M = p.area * self.krT / p.mass
        self._S2k_M = p.area * p.area * p.polytropic / p.mass
        self._bv_M = p.friction / p.mass
        self._bv_M2 = p.friction / (p.mass * p.mass)
        # the polynomials' coefficients, unpacked by psi_phi() every cycle
        self._pa = tuple(float(x) for x in p.phi)
        self._pb = tuple(float(x) for x in p.psi_plus)
        self._pc = tuple(float(x) for x in p.psi_minus)

    def psi_phi(self, y, v, p_P, p_N, jerk_ref, accel=None):
        """Return (Psi, Phi for u >= 0, Phi for u < 0), eq. (3) corrected.

        With ``accel`` None, Psi is eq. (3) as printed (corrected for y_ref''').
        With ``accel`` given (an estimate of dv/dt), the friction term
        -b_v/M^2 [S(p_P - p_N) - b_v v] is replaced by -b_v/M * accel: it then
        no longer hides b_v F/M^2 inside Delta, which becomes -dF/dt / M only
        (docs/control.md, "Psi with the estimated acceleration").

        Hot path: :meth:`psi_phi_reference` with the polynomials written out
        (same operations, same order: bit-identical; tests/test_model.py).
        """
        S, V0, c, S2k_M, bv_M2, bv, bv_M = self.S, self.V0, self._SkrT_M, self._S2k_M, self._bv_M2, self.bv, self._bv_M
        a0, a1, a2, a3, a4, a5 = self._pa
        b0, b1, b2, b3, b4, b5 = self._pb
        c0, c1, c2, c3, c4, c5 = self._pc
        V_P = V0 + S * y
        V_N = V0 - S * y
        inv_P = 1.0 / V_P
        inv_N = 1.0 / V_N
        psi = (c * ((((((a0 * p_P + a1) * p_P + a2) * p_P + a3) * p_P + a4) * p_P + a5) * inv_P
                    - (((((a0 * p_N + a1) * p_N + a2) * p_N + a3) * p_N + a4) * p_N + a5) * inv_N)
               - S2k_M * v * (p_P * inv_P + p_N * inv_N) - jerk_ref)
        if accel is None:
            psi -= bv_M2 * (S * (p_P - p_N) - bv * v)
        else:
            psi -= bv_M * accel
        pp = ((((b0 * p_P + b1) * p_P + b2) * p_P + b3) * p_P + b4) * p_P + b5   # psi+(p_P)
        mp = ((((c0 * p_P + c1) * p_P + c2) * p_P + c3) * p_P + c4) * p_P + c5   # psi-(p_P)
        pn = ((((b0 * p_N + b1) * p_N + b2) * p_N + b3) * p_N + b4) * p_N + b5   # psi+(p_N)
        mn = ((((c0 * p_N + c1) * p_N + c2) * p_N + c3) * p_N + c4) * p_N + c5   # psi-(p_N)
        return psi, c * (pp * inv_P + mn * inv_N), c * (mp * inv_P + pn * inv_N)

    # --- eq. (1) ------------------------------------------------------------
    def derivatives(self, y, v, p_P, p_N, u, force):
        """Right-hand side of eq. (1): (dy, dv, dp_P, dp_N)."""
        S = self.S
        V_P = self.V0 + S * y
        V_N = self.V0 - S * y
        if u >= 0.0:
            psi_P = self.psi_plus(p_P)
            psi_N = self.psi_minus(p_N)
        else:
            psi_P = self.psi_minus(p_P)
            psi_N = self.psi_plus(p_N)
        krT = self.krT
        dp_P = krT / V_P * (self.phi(p_P) + psi_P * u - self.S_over_rT * p_P * v)
        dp_N = krT / V_N * (self.phi(p_N) - psi_N * u + self.S_over_rT * p_N * v)
        dv = (S * (p_P - p_N) - self.bv * v - force) / self.M
        return v, dv, dp_P, dp_N

    def acceleration(self, v, p_P, p_N, force):
        return (self.S * (p_P - p_N) - self.bv * v - force) / self.M

    # --- eq. (3), corrected -------------------------------------------------
    def psi_phi_reference(self, y, v, p_P, p_N, jerk_ref, accel=None):
        """:meth:`psi_phi` in its readable form (the polynomials as methods): the reference
        the hot-path form is tested against."""
        S = self.S
        V_P = self.V0 + S * y
        V_N = self.V0 - S * y
        inv_P = 1.0 / V_P
        inv_N = 1.0 / V_N
        psi = (self._SkrT_M * (self.phi(p_P) * inv_P - self.phi(p_N) * inv_N)
               - self._S2k_M * v * (p_P * inv_P + p_N * inv_N) - jerk_ref)
        if accel is None:
            psi -= self._bv_M2 * (S * (p_P - p_N) - self.bv * v)
        else:
            psi -= self._bv_M * accel
        c = self._SkrT_M
        phi_pos = c * (self.psi_plus(p_P) * inv_P + self.psi_minus(p_N) * inv_N)
        phi_neg = c * (self.psi_minus(p_P) * inv_P + self.psi_plus(p_N) * inv_N)
        return psi, phi_pos, phi_neg

    def delta(self, force, force_rate):
        """Delta of eq. (3) as printed: b_v F/M^2 - dF/dt / M (m/s^3)."""
        return self._bv_M2 * force - force_rate / self.M

    def jerk(self, y, v, p_P, p_N, u, force, force_rate):
        """d(dv/dt)/dt along eq. (1): the exact plant jerk, for tests."""
        _, dv, dp_P, dp_N = self.derivatives(y, v, p_P, p_N, u, force)
        return (self.S * (dp_P - dp_N) - self.bv * dv - force_rate) / self.M

    def equilibrium_pressure(self) -> float:
        """The root of phi between exhaust and supply pressure (u = 0, v = 0 equilibrium)."""
        lo, hi = self.params.exhaust_pressure, self.params.supply_pressure
        if self.phi(lo) * self.phi(hi) > 0:
            raise ValueError("plant.phi has no root between exhaust_pressure and supply_pressure")
        from scipy.optimize import brentq  # lazily: scipy.optimize costs ~0.6 s to import

        return brentq(self.phi, lo, hi, xtol=1e-6)


def solve_input(psi, phi_pos, phi_neg, ubar):
    """Solve Psi + Phi(sign u) u = ubar for u consistently with the sign (erratum 3).

    Try u >= 0 with Phi(+); if that yields u < 0 try Phi(-); if neither is
    consistent (possible only where Phi changes sign, outside the operating
    range), return 0.
    """
    need = ubar - psi
    if phi_pos > 0.0:
        u = need / phi_pos
        if u >= 0.0:
            return u
    if phi_neg > 0.0:
        u = need / phi_neg
        if u < 0.0:
            return u
    return 0.0



# --- compensation (controller.compensation): the controller's model of the valve and seals ---
def dead_zone(x, d):
    """The valve's dead band on an opening x (V): x - d above d, x + d below -d, 0 between."""
    if x > d:
        return x - d
    if x < -d:
        return x + d
    return 0.0


def dead_zone_inverse(u, d):
    """The command that gives the opening u through :func:`dead_zone` with half-width d:
    u + d for u > 0, u - d for u < 0, 0 for u = 0 (exact: dead_zone(dead_zone_inverse(u, d), d) == u
    up to rounding)."""
    if u > 0.0:
        return u + d
    if u < 0.0:
        return u - d
    return 0.0


def friction_force(v, coulomb, static, stribeck_velocity, smoothing):
    """The seals' friction at velocity v, smoothed: (F, dF/dv).

    F = tanh(v/eps) [F_c + (F_s - F_c) exp(-(v/v_s)^2)] (the twin's Stribeck curve,
    docs/bench_twin.md, with sign(v) replaced by tanh(v/eps), eps = ``smoothing``);
    no peak when static <= coulomb.
    """
    if coulomb <= 0.0 and static <= 0.0:
        return 0.0, 0.0
    th = math.tanh(v / smoothing)
    peak = static - coulomb
    if peak > 0.0:
        r = v / stribeck_velocity
        ex = math.exp(-r * r)
        g = coulomb + peak * ex
        dg = -2.0 * peak * ex * r / stribeck_velocity
    else:
        g = coulomb
        dg = 0.0
    return th * g, (1.0 - th * th) / smoothing * g + th * dg

#!/usr/bin/env python3
r"""Loop analysis of the bench's closed loop, linearised about an operating point (issue 24, item 1).

The loop, broken at the valve command u (V, what the controller sends)::

    u --z^-Nc--> ZOH --> spool (omega_v, zeta_v) --> eq. (1) linearised --> (y, p_P, p_N)
      <--------------- controller (discrete, linear) <----------- z^-Nm <--'

* **Plant**: eq. (1) about (y0, p_P0, p_N0, v = 0), states (y, v, p_P, p_N); the valve opening
  enters through flow_scale * psi. At a symmetric operating point (p_P0 = p_N0) the gain is
  the same for both signs of u (psi(+)(p_P) + psi(-)(p_N) = psi(-)(p_P) + psi(+)(p_N)), so the
  sign-dependent flow is linear there. ``stuck=True`` holds the carriage (static friction
  above the cycle's force): then only the two chambers remain.
* **Spool**: omega_v^2 / (s^2 + 2 zeta_v omega_v s + omega_v^2), discretised with the plant by
  a zero-order hold at the loop period (exact), the link delays as z^-N.
* **Controller** (:func:`ismc_controller`): today's ``ismc`` with the Kalman estimator, the 2-DOF
  tracking gain K (after tF: u_n = -K x), Psi linearised about the point, u = (ubar - Psi)/Phi,
  and the implicit super-twisting observer in its small-signal form, or with describing-function
  gains (below). Any other linear controller (:func:`cascade_controller`, or one built by hand)
  is an LTI system from (y, p_P, p_N) to u and goes through the same :func:`analyse_loop`.

The implicit observer (G = [0 0 1], so s = x3 = sigma''), written with the prediction error
xi = s_k - s_hat_{k-1} - T (ubar_{k-1} + nu1_{k-1}) and e_k the solution of
e + T k1 |e|^1/2 sign e + T^2 k2 sign e = xi, is exactly::

    z_k    = nu1_{k-1} + h(xi_k) / T,        h(xi) = xi - e(xi)   (odd, memoryless)
    nu1_k  = nu1_{k-1} + T k2 sat(xi_k / (T^2 k2))
    s_hat_k = s_k - xi_k + h(xi_k)

For |xi| <= T^2 k2, h(xi) = xi and sat = xi/(T^2 k2): the observer is then the linear
one-sample estimate Delta_hat_k = (x3_k - x3_{k-1})/T - ubar_{k-1}, so u_d = -Delta_hat closes a
loop on the estimated acceleration with gain 1/T. For larger |xi|, h grows like
T k1 |xi|^1/2 and its describing function N_h(A) falls: the loop's gain falls with the amplitude,
and the limit cycle sits where the describing-function loop is marginally stable
(:func:`limit_cycle`).

Pure functions of parameters; :func:`from_config` reads them from an epneu-rt configuration.
CLI: ``python research/loop_analysis.py [--config configs/sim.yaml] [--set key=value ...]``.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace

import numpy as np

import control as ct


# --------------------------------------------------------------------------------------------
# parameters
@dataclass(frozen=True)
class Bench:
    """The plant's parameters (SI; pressures Pa absolute; u in V)."""

    mass: float = 3.4
    friction: float = 50.0          # b_v, N s/m
    area: float = 0.0045
    half_volume: float = 3.40e-4
    polytropic: float = 1.2
    gas_constant: float = 287.0
    temperature: float = 293.0
    exhaust_pressure: float = 1.0e5
    supply_pressure: float = 7.0e5
    phi: tuple = ()
    psi_plus: tuple = ()
    psi_minus: tuple = ()
    flow_scale: float = 1.0
    valve_hz: float = 0.0           # 0: no spool dynamics
    valve_zeta: float = 0.7
    dead_zone: float = 0.0          # V
    valve_offset: float = 0.0       # V
    coulomb: float = 0.0            # N
    breakaway: float = 0.0          # N
    delay_command: int = 0          # loop periods
    delay_measurement: int = 0
    period: float = 1e-3            # s

    @property
    def krT(self) -> float:
        return self.polytropic * self.gas_constant * self.temperature


@dataclass(frozen=True)
class OperatingPoint:
    y: float
    p_P: float
    p_N: float


def _poly(c):
    return np.poly1d(np.asarray(c, dtype=float))


def equilibrium_pressure(bench: Bench) -> float:
    """The root of phi between exhaust and supply (the u = 0, v = 0 equilibrium), Pa."""
    from scipy.optimize import brentq

    return brentq(_poly(bench.phi), bench.exhaust_pressure, bench.supply_pressure, xtol=1e-6)


def operating_point(bench: Bench, y: float = 0.0, load: float = 0.0) -> OperatingPoint:
    """Rest at position y (m) under an external force ``load`` (N): S (p_P - p_N) = load, the
    mean pressure at phi's root."""
    p0 = equilibrium_pressure(bench)
    dp = load / bench.area
    return OperatingPoint(y, p0 + 0.5 * dp, p0 - 0.5 * dp)


def air_spring_stiffness(bench: Bench, op: OperatingPoint) -> float:
    """The closed chambers' stiffness k S^2 (p_P/V_P + p_N/V_N), N/m (polytropic exponent k)."""
    S, V0 = bench.area, bench.half_volume
    return bench.polytropic * S * S * (op.p_P / (V0 + S * op.y) + op.p_N / (V0 - S * op.y))


def pressure_leak_rate(bench: Bench, op: OperatingPoint) -> float:
    """-d(dp/dt)/dp at command 0 in chamber P (1/s): how fast a chamber's pressure returns to
    phi's root through the valve's leakage flow (the air spring fades below this rate)."""
    V = bench.half_volume + bench.area * op.y
    return -bench.krT / V * np.polyder(_poly(bench.phi))(op.p_P)


def valve_flow_gain(bench: Bench, op: OperatingPoint) -> float:
    """d/du of the pneumatic force's rate, S (dp_P/dt - dp_N/dt) per V of opening, N/(s V)
    (the same for both signs of u at a symmetric point; the mean of the two otherwise)."""
    S, V0, krT, fs = bench.area, bench.half_volume, bench.krT, bench.flow_scale
    pp, pm = _poly(bench.psi_plus), _poly(bench.psi_minus)
    VP, VN = V0 + S * op.y, V0 - S * op.y
    pos = pp(op.p_P) / VP + pm(op.p_N) / VN
    neg = pm(op.p_P) / VP + pp(op.p_N) / VN
    return S * krT * fs * 0.5 * (pos + neg)


# --------------------------------------------------------------------------------------------
# plant
def plant_continuous(bench: Bench, op: OperatingPoint, stuck: bool = False, with_load: bool = False) -> ct.StateSpace:
    """Eq. (1) linearised: input the valve opening (V) (and with ``with_load`` the external force
    F_ext (N) as a second input), outputs (y, p_P, p_N) in m, Pa, Pa.

    States (y, v, p_P, p_N), or (p_P, p_N) with ``stuck`` (carriage held by static friction,
    y and v outputs/constants). Per-chamber flow gains are the mean of the two signs (a
    sinusoid's describing function of a gain that depends on sign u)."""
    S, V0, M, bv, krT, fs = bench.area, bench.half_volume, bench.mass, bench.friction, bench.krT, bench.flow_scale
    VP, VN = V0 + S * op.y, V0 - S * op.y
    dphi = np.polyder(_poly(bench.phi))
    pp, pm = _poly(bench.psi_plus), _poly(bench.psi_minus)
    bP = krT / VP * fs * 0.5 * (pp(op.p_P) + pm(op.p_P))
    bN = -krT / VN * fs * 0.5 * (pm(op.p_N) + pp(op.p_N))
    aPP = krT / VP * dphi(op.p_P)
    aNN = krT / VN * dphi(op.p_N)
    aPv = -bench.polytropic * S * op.p_P / VP
    aNv = bench.polytropic * S * op.p_N / VN
    if stuck:
        A = np.array([[aPP, 0.0], [0.0, aNN]])
        B = np.array([[bP], [bN]])
        C = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    else:
        A = np.array([[0.0, 1.0, 0.0, 0.0],
                      [0.0, -bv / M, S / M, -S / M],
                      [0.0, aPv, aPP, 0.0],
                      [0.0, aNv, 0.0, aNN]])
        B = np.array([[0.0], [0.0], [bP], [bN]])
        C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    if with_load:
        if stuck:
            raise ValueError("a stuck carriage takes no load (with_load needs stuck=False)")
        B = np.hstack([B, [[0.0], [-1.0 / M], [0.0], [0.0]]])
        return ct.ss(A, B, C, np.zeros((3, 2)), inputs=["opening", "F_ext"], outputs=["y", "p_P", "p_N"])
    return ct.ss(A, B, C, np.zeros((3, 1)), inputs=["opening"], outputs=["y", "p_P", "p_N"])


def spool(bench: Bench) -> ct.StateSpace:
    """The spool's second-order lag (unity when ``valve_hz`` is 0)."""
    if bench.valve_hz <= 0.0:
        return ct.ss([], [], [], [[1.0]])
    w = 2.0 * math.pi * bench.valve_hz
    return ct.tf2ss(ct.tf([w * w], [1.0, 2.0 * bench.valve_zeta * w, w * w]))


def delay(n: int, dt: float, channels: int = 1) -> ct.StateSpace:
    """z^-n on each of ``channels`` signals (a pure gain 1 for n = 0)."""
    if n <= 0:
        return ct.ss([], [], [], np.eye(channels), dt)
    m = n * channels
    A = np.zeros((m, m))
    A[channels:, :-channels] = np.eye(m - channels)
    B = np.zeros((m, channels))
    B[:channels, :] = np.eye(channels)
    C = np.zeros((channels, m))
    C[:, -channels:] = np.eye(channels)
    return ct.ss(A, B, C, np.zeros((channels, channels)), dt)


def plant_discrete(bench: Bench, op: OperatingPoint, stuck: bool = False) -> ct.StateSpace:
    """u (V, the command written) -> (y, p_P, p_N) as the controller reads them: command delay,
    zero-order hold, spool, eq. (1), measurement delay."""
    cont = ct.series(spool(bench), plant_continuous(bench, op, stuck))
    disc = ct.c2d(cont, bench.period, "zoh")
    return ct.series(delay(bench.delay_command, bench.period, 1), disc,
                     delay(bench.delay_measurement, bench.period, 3))


def plant_discrete_with_load(bench: Bench, op: OperatingPoint) -> ct.StateSpace:
    """:func:`plant_discrete` with the external force as a second input (held over each period,
    not delayed): inputs (u, F_ext), outputs (y, p_P, p_N) as the controller reads them."""
    sp = spool(bench)
    n = sp.nstates
    pc = plant_continuous(bench, op, with_load=True)
    # spool on the first input only: [u, F] -> [opening, F] -> plant
    A = np.block([[sp.A, np.zeros((n, pc.nstates))], [pc.B[:, :1] @ sp.C, pc.A]]) if n else pc.A
    B = (np.block([[sp.B, np.zeros((n, 1))], [pc.B[:, :1] @ sp.D, pc.B[:, 1:]]]) if n
         else np.hstack([pc.B[:, :1] * float(np.asarray(sp.D).ravel()[0]), pc.B[:, 1:]]))
    C = np.hstack([np.zeros((3, n)), pc.C]) if n else pc.C
    disc = ct.c2d(ct.ss(A, B, C, np.zeros((3, 2))), bench.period, "zoh")
    dc, dm = delay(bench.delay_command, bench.period, 1), delay(bench.delay_measurement, bench.period, 3)
    inp = ct.append(dc, ct.ss([], [], [], [[1.0]], bench.period))
    return ct.series(inp, disc, dm)


def load_step_response(bench: Bench, op: OperatingPoint, C: ct.StateSpace, force: float,
                       duration: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, y): the linearised closed loop's position after a step of the external force at t = 0
    (N), the controller ``C`` ((y, p_P, p_N) -> u, first output) on the plant. The measured (delayed) position."""
    P = plant_discrete_with_load(bench, op)
    C1 = C[0, :] if C.noutputs > 1 else C
    Ap, Bu, Bf, Cp = P.A, P.B[:, :1], P.B[:, 1:], P.C
    Ac, Bc, Cc, Dc = C1.A, C1.B, C1.C, C1.D
    npx, ncx = Ap.shape[0], Ac.shape[0]
    A = np.block([[Ap + Bu @ Dc @ Cp, Bu @ Cc], [Bc @ Cp, Ac]])
    Bf_cl = np.vstack([Bf, np.zeros((ncx, 1))])
    n = int(round(duration / bench.period))
    x = np.zeros(npx + ncx)
    y = np.empty(n)
    for k in range(n):
        y[k] = Cp[0] @ x[:npx]
        x = A @ x + Bf_cl[:, 0] * force
    return np.arange(n) * bench.period, y


def passive_step_peak(force: float, stiffness: float, zeta: float) -> float:
    """Peak excursion of a mass on a spring of ``stiffness`` with damping ratio zeta under a
    force step: F/k (1 + exp(-pi zeta / sqrt(1 - zeta^2))) (zeta < 1)."""
    return force / stiffness * (1.0 + math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta)))


def triple_pole_bandwidth(force: float, mass: float, peak: float) -> float:
    """The closed-loop bandwidth omega (rad/s) a position loop with all three poles at -omega
    (PID on the mass: x/F = s / (M (s + omega)^3)) needs for a step's peak to stay within
    ``peak``: x(t) = F t^2 e^(-omega t) / (2 M), peak 2 e^-2 F / (M omega^2) at t = 2/omega."""
    return math.sqrt(2.0 * math.exp(-2.0) * force / (mass * peak))


def lq_load_step_bound(bench: Bench, op: OperatingPoint, q_position: float, q_integral: float,
                       force: float, duration: float = 3.0) -> tuple[float, float, float]:
    """What full-state feedback could do against a load step: the discrete LQ regulator on every
    state of :func:`plant_discrete_with_load` (the link's queued commands, the spool, the
    chambers, the carriage: all known exactly, no estimator) plus the integral of y, with
    weights q_position on y^2 and q_integral on (int y)^2, R = 1 (V^-2). Returns (peak |y|,
    max |y| from 0.5 s after the step, max |u|) for a step of ``force`` N. A bound for any
    controller on this actuator path with the same command: it ignores saturation, friction
    and noise."""
    P = plant_discrete_with_load(bench, op)
    A, Bu, Bf, C = P.A, P.B[:, :1], P.B[:, 1:], P.C
    n = A.shape[0]
    Aa = np.block([[A, np.zeros((n, 1))], [C[:1], np.ones((1, 1))]])
    Ba = np.vstack([Bu, [[0.0]]])
    Bfa = np.vstack([Bf, [[0.0]]])[:, 0]
    cy = np.r_[C[0], 0.0]
    Q = q_position * np.outer(cy, cy) + 1e-9 * np.eye(n + 1)
    Q[-1, -1] += q_integral * bench.period
    K, _S, _E = ct.dlqr(Aa, Ba, Q, np.eye(1))
    Acl = Aa - Ba @ K
    x = np.zeros(n + 1)
    steps = int(round(duration / bench.period))
    ys, us = np.empty(steps), np.empty(steps)
    for k in range(steps):
        us[k] = -(K @ x)[0]
        ys[k] = cy @ x
        x = Acl @ x + Bfa * force
    k05 = int(round(0.5 / bench.period))
    return float(np.abs(ys).max()), float(np.abs(ys[k05:]).max()), float(np.abs(us).max())


def lag_deg(bench: Bench, f_hz):
    """Phase lag (deg, positive) of spool + link delays + ZOH at f_hz: what the actuator path adds
    to any loop closed through the valve."""
    f = np.asarray(f_hz, dtype=float)
    T = bench.period
    lag = 360.0 * f * T * (bench.delay_command + bench.delay_measurement + 0.5)
    if bench.valve_hz > 0.0:
        r = f / bench.valve_hz
        lag = lag + np.degrees(np.arctan2(2.0 * bench.valve_zeta * r, 1.0 - r * r))
    return lag


def max_crossover_hz(bench: Bench, phase_margin_deg: float, plant_phase_deg: float = -90.0,
                     controller_phase_deg: float = 0.0) -> float:
    """The highest crossover (Hz) a loop can have with the given phase margin, when the rest of
    the loop (plant and controller) contributes a constant phase (e.g. -90: an integrator, the
    force loop; -180 + lead for a position loop on a mass). Bisection on :func:`lag_deg`."""
    budget = 180.0 + plant_phase_deg + controller_phase_deg - phase_margin_deg
    if budget <= 0.0:
        return 0.0
    lo, hi = 0.0, 0.5 / bench.period
    if lag_deg(bench, hi) < budget:
        return hi
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if lag_deg(bench, mid) < budget:
            lo = mid
        else:
            hi = mid
    return lo


# --------------------------------------------------------------------------------------------
# controllers (discrete LTI: inputs (y, p_P, p_N) deviations, output u)
@dataclass(frozen=True)
class ISMCGains:
    """Today's ismc linearised: what :func:`ismc_controller` needs."""

    period: float
    mass: float
    friction: float
    area: float
    K: tuple                 # 2-DOF tracking gain on (sigma, sigma', sigma'')
    kalman_Ad: np.ndarray    # 6x6
    kalman_K: np.ndarray     # 6x2 correction gain (position, pneumatic force)
    dpsi: tuple              # dPsi / d(y, v, p_P, p_N, a)
    phi: float               # Phi at the point (same for both signs when symmetric)
    k1: float
    k2: float


class _Lin:
    """Affine-free linear expressions over a vector of (states, inputs): a row per signal."""

    def __init__(self, n):
        self.n = n

    def unit(self, i):
        r = np.zeros(self.n)
        r[i] = 1.0
        return r


def ismc_controller(g: ISMCGains, n_h: float = 1.0, n_s: float = 1.0, outputs=("u",)) -> ct.StateSpace:
    """Today's ``ismc`` (Kalman estimator, 2-DOF gain after tF, Psi linearised, implicit
    super-twisting observer) as a discrete LTI system (y, p_P, p_N) -> u.

    ``n_h``, ``n_s``: the observer's describing-function gains (1, 1: small signal). ``outputs``
    may add ``xi`` (the observer's prediction error, the nonlinearity's input) and ``delta_hat``.
    States: the Kalman filter's a-priori (y, v, P, P', F, F'), s_hat, nu1, ubar_prev."""
    T = g.period
    ns, ni = 9, 3
    L = _Lin(ns + ni)
    X = [L.unit(i) for i in range(ns)]
    m_y, m_pP, m_pN = (L.unit(ns + i) for i in range(ni))
    xp = X[:6]
    s_hat, nu1, ubar_prev = X[6], X[7], X[8]
    Kk = np.asarray(g.kalman_K)
    e = [m_y - xp[0], g.area * (m_pP - m_pN) - xp[2]]
    xc = [xp[i] + Kk[i, 0] * e[0] + Kk[i, 1] * e[1] for i in range(6)]
    y_h, v_h = xc[0], xc[1]
    a_h = (xc[2] - g.friction * xc[1] - xc[4]) / g.mass
    xi = a_h - s_hat - T * (ubar_prev + nu1)
    z = nu1 + n_h * xi / T
    nu1_next = nu1 + n_s * xi / T
    s_hat_next = a_h - (1.0 - n_h) * xi
    u_n = -(g.K[0] * y_h + g.K[1] * v_h + g.K[2] * a_h)
    ubar = u_n - z
    dy, dv, dpP, dpN, da = g.dpsi
    psi = dy * y_h + dv * v_h + dpP * m_pP + dpN * m_pN + da * a_h
    u = (ubar - psi) / g.phi
    Ad = np.asarray(g.kalman_Ad)
    nxt = [sum(Ad[i, j] * xc[j] for j in range(6)) for i in range(6)] + [s_hat_next, nu1_next, ubar]
    rows = np.array(nxt)
    sig = {"u": u, "xi": xi, "delta_hat": z}
    out = np.array([sig[o] for o in outputs])
    return ct.ss(rows[:, :ns], rows[:, ns:], out[:, :ns], out[:, ns:], T,
                 inputs=["y", "p_P", "p_N"], outputs=list(outputs))


def cascade_controller(bench: Bench, op: OperatingPoint, k_p: float, kp_pos: float, kd_pos: float,
                       ki_pos: float = 0.0, force_filter_hz: float = 0.0,
                       velocity_filter_hz: float = 50.0) -> ct.StateSpace:
    """A cascade: an inner pressure-difference (force) loop under a PID on position, as a
    discrete LTI system (y, p_P, p_N) -> u.

    Outer: F_ref = -(kp_pos y + kd_pos v_f + ki_pos int y) (N; gains in N/m, N s/m, N/(m s)),
    v_f the backward difference of y through a first-order filter at ``velocity_filter_hz``.
    Within its bandwidth the inner loop holds S (p_P - p_N) at F_ref whatever the motion: it
    replaces the chambers' own stiffness by kp_pos. Inner: u = k_p (F_ref - F_f) (V/N),
    F_f = S (p_P - p_N) through a first-order filter at ``force_filter_hz`` (0: none). The inner
    loop's crossover is about k_p * :func:`valve_flow_gain` / (2 pi) Hz."""
    T = bench.period
    S = bench.area
    # states: y_prev, v_f, int_y, F_f
    ns, ni = 4, 3
    L = _Lin(ns + ni)
    y_prev, v_f, int_y, F_f = (L.unit(i) for i in range(ns))
    m_y, m_pP, m_pN = (L.unit(ns + i) for i in range(ni))
    av = math.exp(-2.0 * math.pi * velocity_filter_hz * T) if velocity_filter_hz > 0 else 0.0
    v_new = av * v_f + (1.0 - av) * (m_y - y_prev) / T
    int_new = int_y + T * m_y
    F_meas = S * (m_pP - m_pN)
    if force_filter_hz > 0:
        af = math.exp(-2.0 * math.pi * force_filter_hz * T)
        F_new = af * F_f + (1.0 - af) * F_meas
        F_used = F_new
    else:
        F_new = F_meas
        F_used = F_meas
    F_ref = -(kp_pos * m_y + kd_pos * v_new + ki_pos * int_new)
    u = k_p * (F_ref - F_used)
    rows = np.array([m_y, v_new, int_new, F_new])
    out = np.array([u])
    return ct.ss(rows[:, :ns], rows[:, ns:], out[:, :ns], out[:, ns:], T,
                 inputs=["y", "p_P", "p_N"], outputs=["u"])


# --------------------------------------------------------------------------------------------
# the loop
@dataclass
class LoopReport:
    gain_margin_db: float
    phase_margin_deg: float
    gain_crossover_hz: float
    phase_crossover_hz: float
    closed_loop_max_abs_pole: float
    stable: bool
    unstable_pole_hz: float      # frequency of the largest closed-loop pole (Hz; 0 if real)


def loop_gain(P: ct.StateSpace, C: ct.StateSpace) -> ct.StateSpace:
    """L = -C P at the valve command: the closed loop is stable iff 1 + L has no zero outside the
    unit circle (negative-feedback convention, so the margins read as usual)."""
    return -ct.series(P, C[0, :] if C.noutputs > 1 else C)


def closed_loop_poles(P: ct.StateSpace, C: ct.StateSpace) -> np.ndarray:
    C1 = C[0, :] if C.noutputs > 1 else C
    cl = ct.feedback(P, C1, sign=+1)    # u = C y + r
    return np.linalg.eigvals(cl.A)


def analyse_loop(P: ct.StateSpace, C: ct.StateSpace) -> LoopReport:
    """Margins of L = -C P read where they matter for the actuator's lag: the phase margin at
    the highest gain crossover (the last frequency where |L| falls through 1), the gain margin at
    the first phase crossover above it (a loop with an integral is conditionally stable at low
    frequency: python-control's single GM would report that one). With no gain crossover the
    fields are NaN. Stability from the closed-loop poles, always."""
    L = loop_gain(P, C)
    gm, pm, _sm, wpc, wgc, _wms = ct.stability_margins(L, returnall=True)
    gm, pm, wpc, wgc = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (gm, pm, wpc, wgc))
    if wgc.size:
        i = int(np.argmax(wgc))
        w_c, pm_c = float(wgc[i]), float(pm[i])
        above = wpc > w_c
        if above.any():
            j = int(np.argmin(np.where(above, wpc, np.inf)))
            w_p, g_p = float(wpc[j]), float(gm[j])
        else:
            w_p, g_p = math.nan, math.inf
    else:
        w_c = pm_c = w_p = math.nan
        g_p = math.inf
    poles = closed_loop_poles(P, C)
    i = int(np.argmax(np.abs(poles)))
    T = P.dt
    f = abs(np.angle(poles[i])) / (2.0 * math.pi * T)
    gm_db = 20.0 * math.log10(g_p) if np.isfinite(g_p) and g_p > 0 else math.inf
    return LoopReport(gm_db, pm_c, w_c / (2 * math.pi), w_p / (2 * math.pi),
                      float(np.abs(poles[i])), bool(np.abs(poles[i]) < 1.0 - 1e-12), float(f))


# --------------------------------------------------------------------------------------------
# describing functions
def describing_function(f, amplitude: float, n: int = 4096) -> float:
    """The first-harmonic gain of a memoryless f for the input A sin(theta): (1/(pi A)) int f sin."""
    th = (np.arange(n) + 0.5) * (2.0 * math.pi / n)
    x = amplitude * np.sin(th)
    y = np.array([f(v) for v in x]) if not hasattr(f, "vectorised") else f(x)
    return float(2.0 / (n * amplitude) * np.sum(y * np.sin(th)))


def dead_zone(x, d):
    return np.where(x > d, x - d, np.where(x < -d, x + d, 0.0))


def dead_zone_df(amplitude: float, d: float) -> float:
    """Closed form for the dead zone of half-width d (slope 1 outside): 1 - (2/pi)(asin r + r sqrt(1-r^2))."""
    if amplitude <= d:
        return 0.0
    r = d / amplitude
    return 1.0 - 2.0 / math.pi * (math.asin(r) + r * math.sqrt(1.0 - r * r))


def observer_h(xi, T: float, k1: float, k2: float):
    """h(xi) = xi - e(xi), e the implicit super-twisting step's solution (vectorised)."""
    xi = np.asarray(xi, dtype=float)
    lim = T * T * k2
    a = T * k1
    ax = np.abs(xi)
    root = 0.5 * (-a + np.sqrt(a * a + 4.0 * np.maximum(ax - lim, 0.0)))
    return np.where(ax <= lim, xi, np.sign(xi) * (a * root + lim))


def observer_df(amplitude: float, T: float, k1: float, k2: float) -> tuple[float, float]:
    """(N_h, N_s): the describing functions of h(xi)/xi and of T^2 k2 sat(xi/(T^2 k2)), input A sin."""
    lim = T * T * k2

    def h(x):
        return observer_h(x, T, k1, k2)

    def s(x):
        return lim * np.clip(x / lim, -1.0, 1.0)

    h.vectorised = s.vectorised = True
    return describing_function(h, amplitude), describing_function(s, amplitude)


@dataclass
class LimitCycle:
    found: bool
    xi_amplitude: float        # m/s^2, the observer's prediction error
    frequency_hz: float
    u_amplitude: float         # V, first harmonic of the command
    force_amplitude: float     # N, first harmonic of S (p_P - p_N) at the plant
    n_h: float
    n_s: float
    position_amplitude: float = math.nan   # m, first harmonic of y


def _critical(P, g, A, f_min_hz: float = 1.0):
    """Largest |pole| among the oscillatory closed-loop poles (above f_min_hz: the integrators'
    real poles at z = 1, flow to position and the mean pressure, do not oscillate)."""
    n_h, n_s = observer_df(A, g.period, g.k1, g.k2)
    C = ismc_controller(g, n_h, n_s, outputs=("u", "xi"))
    poles = closed_loop_poles(P, C)
    osc = poles[np.abs(np.angle(poles)) > 2 * math.pi * f_min_hz * g.period]
    return (float(np.max(np.abs(osc))) if osc.size else 0.0), n_h, n_s


def limit_cycle(P: ct.StateSpace, g: ISMCGains, lo: float = 1e-5, hi: float = 1e4) -> LimitCycle:
    """The describing-function limit cycle of the ismc loop: the amplitude A of xi at which the
    loop with the observer's DF gains is marginally stable (largest closed-loop pole on the unit
    circle), its frequency, and the command's and the force's amplitudes from that mode's
    eigenvector. Not found when the loop is stable at small amplitude (no self-excited cycle)
    or unstable at every amplitude."""
    r_lo = _critical(P, g, lo)[0]
    r_hi = _critical(P, g, hi)[0]
    if not (r_lo > 1.0 > r_hi):
        return LimitCycle(False, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)
    a, b = math.log(lo), math.log(hi)
    for _ in range(60):
        mid = 0.5 * (a + b)
        if _critical(P, g, math.exp(mid))[0] > 1.0:
            a = mid
        else:
            b = mid
    A = math.exp(0.5 * (a + b))
    n_h, n_s = observer_df(A, g.period, g.k1, g.k2)
    C = ismc_controller(g, n_h, n_s, outputs=("u", "xi"))
    # closed loop with u and xi as outputs: states [plant; controller]
    cl = ct.feedback(P, C[0, :], sign=+1)
    w, V = np.linalg.eig(cl.A)
    osc = np.abs(np.angle(w)) > 2 * math.pi * 1.0 * g.period
    i = int(np.argmax(np.where(osc, np.abs(w), -1.0)))
    v = V[:, i]
    npl = P.nstates
    xp_, xc_ = v[:npl], v[npl:]
    m = P.C @ xp_                                   # plant outputs (y, p_P, p_N), D = 0
    u = (C.C[0] @ xc_ + C.D[0] @ m)
    xi = (C.C[1] @ xc_ + C.D[1] @ m)
    scale = A / abs(xi)
    # the pneumatic force S (p_P - p_N) as measured (the delay shifts it, its amplitude is the plant's)
    force = g.area * (m[1] - m[2])
    return LimitCycle(True, A, abs(np.angle(w[i])) / (2 * math.pi * P.dt), abs(u) * scale,
                      abs(force) * scale, n_h, n_s, abs(m[0]) * scale)


def coulomb_df_damping(coulomb: float, velocity_amplitude: float) -> float:
    """The describing function of a Coulomb force F_c sign(v) for v = V sin: an equivalent
    viscous damping 4 F_c / (pi V) (N s/m), the seals reversing every half cycle."""
    return 4.0 * coulomb / (math.pi * velocity_amplitude) if velocity_amplitude > 0 else math.inf


def limit_cycle_with_friction(bench: Bench, op: OperatingPoint, g: ISMCGains, iterations: int = 30) -> tuple:
    """The DF cycle with the seals' Coulomb friction as its describing function too (equivalent
    damping at the cycle's own velocity amplitude, fixed-point iteration; the reversals at every
    half cycle, i.e. where the reference's own velocity is small). Returns (LimitCycle, damping)."""
    c = 0.0
    lc = limit_cycle(plant_discrete(bench, op), g)
    for _ in range(iterations):
        if not lc.found:
            break
        v = 2 * math.pi * lc.frequency_hz * lc.position_amplitude
        c_new = coulomb_df_damping(bench.coulomb, v)
        c = c_new if c == 0.0 else math.sqrt(c * c_new)        # damped (geometric) update
        lc = limit_cycle(plant_discrete(replace(bench, friction=bench.friction + c), op), g)
    return lc, c


# --------------------------------------------------------------------------------------------
# from a configuration
def bench_from_config(cfg) -> Bench:
    p = cfg["plant"]
    v = p["valve"]
    d = cfg["sim"]["delay_cycles"]
    return Bench(mass=p["mass"], friction=p["friction"], area=p["area"], half_volume=p["half_volume"],
                 polytropic=p["polytropic"], gas_constant=p["gas_constant"], temperature=p["temperature"],
                 exhaust_pressure=p["exhaust_pressure"], supply_pressure=p["supply_pressure"],
                 phi=tuple(p["phi"]), psi_plus=tuple(p["psi_plus"]), psi_minus=tuple(p["psi_minus"]),
                 flow_scale=v["flow_scale"], valve_hz=v["bandwidth_hz"], valve_zeta=v["damping"],
                 dead_zone=v["dead_zone"], valve_offset=v["offset"], coulomb=p["coulomb_friction"],
                 breakaway=max(p["static_friction"], p["coulomb_friction"]),
                 delay_command=d["command"], delay_measurement=d["measurement"],
                 period=1.0 / cfg["loop"]["rate_hz"])


def ismc_gains_from_config(cfg, op: OperatingPoint) -> ISMCGains:
    """The ismc's linearised gains from the configuration (the controller's own model of the
    bench: ``plant`` with ``controller.model`` overrides), through epneu-rt's own design code."""
    from epneu_rt.control import design as dm
    from epneu_rt.control.kalman import KalmanEstimator
    from epneu_rt.control.model import BenchModel, BenchParams, controller_model_section
    from epneu_rt.control.params import section

    c = cfg["controller"]
    if c["kind"] != "ismc" or c["estimator"] != "kalman" or c["tracking_q"] is None:
        raise ValueError("ismc_gains_from_config covers controller.kind ismc with the kalman estimator "
                         "and a tracking_q (setting G, configs/twin.yaml + twin-tuned.yaml)")
    if c["observer"]["G"] not in ([0.0, 0.0, 1.0], (0.0, 0.0, 1.0)) or c["observer"]["discretisation"] != "implicit":
        raise ValueError("the observer's linearisation assumes G = [0, 0, 1], implicit")
    params = section(c)
    bench = BenchParams.from_config(controller_model_section(cfg["plant"], c["model"]))
    T = 1.0 / cfg["loop"]["rate_hz"]
    est = KalmanEstimator.from_params(bench, params.kalman, T)
    Ad, Kk, _P = est._gains(T)          # the filter's own discretisation and gain
    model = BenchModel(bench)
    use_accel = params.psi_form == "estimated_acceleration"
    x0 = [op.y, 0.0, op.p_P, op.p_N, 0.0]

    def psi(x):
        return model.psi_phi(x[0], x[1], x[2], x[3], 0.0, x[4] if use_accel else None)[0]

    steps = [1e-7, 1e-6, 1.0, 1.0, 1e-4]
    grad = []
    for i, h in enumerate(steps):
        xp, xm = list(x0), list(x0)
        xp[i] += h
        xm[i] -= h
        grad.append((psi(xp) - psi(xm)) / (2 * h))
    _, phi_pos, phi_neg = model.psi_phi(op.y, 0.0, op.p_P, op.p_N, 0.0, 0.0 if use_accel else None)
    return ISMCGains(period=T, mass=bench.mass, friction=bench.friction, area=bench.area,
                     K=tuple(float(k) for k in dm.lqr_gain(params.tracking_q)),
                     kalman_Ad=np.array(Ad), kalman_K=np.array(Kk), dpsi=tuple(grad),
                     phi=0.5 * (phi_pos + phi_neg), k1=params.observer.k1, k2=params.observer.k2)


def load_config(path, sets=()):
    from epneu_rt import config

    return config.load(path, list(sets))


# --------------------------------------------------------------------------------------------
# CLI
def _fmt(x, f=".3g"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, f)


def report(cfg, out=sys.stdout, load: float = 0.0) -> dict:
    """Print the analysis tables for a configuration; return the numbers."""
    b = bench_from_config(cfg)
    op = operating_point(b, 0.0, load)
    g = ismc_gains_from_config(cfg, op)
    res = {}
    k_air = air_spring_stiffness(b, op)
    w_air = math.sqrt(k_air / b.mass)
    print(f"operating point: y = {op.y*1e3:.1f} mm, p_P = {op.p_P/1e5:.4f} bar, p_N = {op.p_N/1e5:.4f} bar "
          f"(load {load:g} N)", file=out)
    print(f"air spring k S^2 (p_P/V_P + p_N/V_N) = {k_air/1e3:.1f} kN/m; with the 3.4 kg carriage "
          f"{w_air:.0f} rad/s = {w_air/2/math.pi:.1f} Hz, damping by b_v: zeta = "
          f"{b.friction/(2*math.sqrt(k_air*b.mass)):.3f}; leakage fades it below "
          f"{pressure_leak_rate(b, op):.2g} 1/s", file=out)
    print(f"valve force gain S d(p_P - p_N)/dt per V: {valve_flow_gain(b, op):.4g} N/(s V); "
          f"controller's Phi = {g.phi:.4g} m/s^3 per V", file=out)
    res.update(k_air=k_air, w_air=w_air, force_gain=valve_flow_gain(b, op), phi=g.phi)
    print("\nloop at the valve command (L = -C P), small-signal observer:", file=out)
    print("| case | GM dB | PM deg | gain crossover Hz | phase crossover Hz | max abs CL pole | stable | at Hz |",
          file=out)
    print("|---|---|---|---|---|---|---|---|", file=out)
    cases = [("the twin (sliding)", b, False), ("the twin, carriage stuck", b, True),
             ("no link delay", replace(b, delay_command=0, delay_measurement=0), False),
             ("no spool dynamics", replace(b, valve_hz=0.0), False),
             ("neither", replace(b, valve_hz=0.0, delay_command=0, delay_measurement=0), False)]
    res["cases"] = {}
    for name, bb, stuck in cases:
        P = plant_discrete(bb, op, stuck)
        r = analyse_loop(P, ismc_controller(g))
        res["cases"][name] = r
        print(f"| {name} | {_fmt(r.gain_margin_db, '.2f')} | {_fmt(r.phase_margin_deg, '.1f')} | "
              f"{_fmt(r.gain_crossover_hz, '.1f')} | {_fmt(r.phase_crossover_hz, '.1f')} | "
              f"{r.closed_loop_max_abs_pole:.4f} | {'yes' if r.stable else 'NO'} | {r.unstable_pole_hz:.1f} |",
              file=out)
    print("\nloop gain L = -C P of the twin (sliding), small-signal observer:", file=out)
    Lt = loop_gain(plant_discrete(b, op), ismc_controller(g))
    fl = [1, 5, 10, 20, 37, 53, 84, 150, 300]
    resp = [complex(Lt(np.exp(2j * math.pi * f * b.period))) for f in fl]
    print("| f Hz | " + " | ".join(str(f) for f in fl) + " |", file=out)
    print("|---" * (len(fl) + 1) + "|", file=out)
    print("| abs L dB | " + " | ".join(f"{20*math.log10(abs(r)):.1f}" for r in resp) + " |", file=out)
    print("| phase deg | " + " | ".join(f"{math.degrees(np.angle(r)):.0f}" for r in resp) + " |", file=out)
    print("\ndescribing-function limit cycle (observer's h and sat, input xi = A sin):", file=out)
    print("| case | A (xi) m/s^2 | f Hz | u first harmonic V | force first harmonic N | N_h | N_s |", file=out)
    print("|---|---|---|---|---|---|---|", file=out)
    res["cycles"] = {}
    for name, bb, stuck in cases:
        P = plant_discrete(bb, op, stuck)
        lc = limit_cycle(P, g)
        res["cycles"][name] = lc
        print(f"| {name} | {_fmt(lc.xi_amplitude, '.4g')} | {_fmt(lc.frequency_hz, '.1f')} | "
              f"{_fmt(lc.u_amplitude, '.3f')} | {_fmt(lc.force_amplitude, '.1f')} | {_fmt(lc.n_h, '.3g')} | {_fmt(lc.n_s, '.3g')} |", file=out)
    lc = res["cycles"]["the twin (sliding)"]
    if lc.found:
        v_amp = 2 * math.pi * lc.frequency_hz * lc.position_amplitude
        print(f"the twin's cycle: position {lc.position_amplitude*1e6:.1f} um, velocity {v_amp*1e3:.2f} mm/s "
              f"(first harmonics) against the reference's 40 mm/s peak: the seals' friction reverses only "
              f"where |y_ref'| < {v_amp*1e3:.2f} mm/s", file=out)
        # the valve's dead band and the controller's inverse of it, at the cycle's command amplitude
        cm = cfg["controller"]["compensation"]
        dc, oc = cm["valve_dead_zone"], cm["valve_offset"]

        def net(x):
            cmd = np.where(x > 0, x + dc, np.where(x < 0, x - dc, 0.0)) - oc
            return dead_zone(cmd + b.valve_offset, b.dead_zone)

        net.vectorised = True
        lcf, c_eq = limit_cycle_with_friction(b, op, g)
        res["cycle_with_friction"] = (lcf, c_eq)
        if lcf.found and c_eq > 1e6:
            print(f"with the seals' {b.coulomb:g} N Coulomb friction as a describing function reversing every half "
                  f"cycle: no finite solution (the equivalent damping 4 F_c/(pi V) grows as the motion shrinks, "
                  f"until the carriage sticks: the 'carriage stuck' row); the cycle seen is the sliding one, the "
                  f"seals biased by the reference's motion", file=out)
        elif lcf.found:
            print(f"with the seals' {b.coulomb:g} N Coulomb friction as a describing function (equivalent damping "
                  f"{c_eq:.0f} N s/m at the cycle's velocity): {lcf.frequency_hz:.1f} Hz, u {lcf.u_amplitude:.3f} V, "
                  f"force {lcf.force_amplitude:.1f} N, position {lcf.position_amplitude*1e6:.1f} um", file=out)
        for A in (lc.u_amplitude, 0.1):
            print(f"valve at u amplitude {A:.3g} V: dead band {b.dead_zone*1e3:g} mV alone DF "
                  f"{dead_zone_df(A, b.dead_zone):.4f}; with the controller's inverse ({dc*1e3:.1f} mV, "
                  f"offset {oc*1e3:.1f} mV) DF {describing_function(net, A):.4f}", file=out)
    print("\nphase lag of spool + delays + ZOH (deg):", file=out)
    fs = [5, 10, 15, 20, 30, 37, 50, 60]
    print("| f Hz | " + " | ".join(str(f) for f in fs) + " |", file=out)
    print("|---" * (len(fs) + 1) + "|", file=out)
    print("| lag | " + " | ".join(f"{lag_deg(b, f):.1f}" for f in fs) + " |", file=out)
    print("\nhighest crossover for a phase margin (Hz):", file=out)
    print("| loop | PM 30 | PM 45 | PM 60 |", file=out)
    print("|---|---|---|---|", file=out)
    for name, ph in (("integrator (force loop above the air-spring mode)", -90.0),
                     ("mass + PD with 60 deg lead (position loop)", -120.0)):
        vals = [max_crossover_hz(b, pm, ph) for pm in (30, 45, 60)]
        print(f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals) + " |", file=out)
    print("\nload steps (design rules; linear, no friction):", file=out)
    for F in (150.0, 300.0):
        print(f"+{F:g} N: static on the air spring {F/k_air*1e3:.2f} mm; passive peak with b_v's "
              f"zeta {b.friction/(2*math.sqrt(k_air*b.mass)):.3f}: "
              f"{passive_step_peak(F, k_air, b.friction/(2*math.sqrt(k_air*b.mass)))*1e3:.2f} mm, with zeta 0.7: "
              f"{passive_step_peak(F, k_air, 0.7)*1e3:.2f} mm; unopposed it crosses 72 mm in "
              f"{math.sqrt(2*b.mass*0.072/F)*1e3:.0f} ms", file=out)
    w3 = triple_pole_bandwidth(150.0, b.mass, 2e-3)
    print(f"a PID on the mass with all three poles at -w keeps 150 N within 2 mm for w >= {w3:.0f} rad/s "
          f"({w3/2/math.pi:.1f} Hz); the actuator's lag there: {lag_deg(b, w3/2/math.pi):.0f} deg", file=out)
    print("\nfull-state LQ (every state known, no estimator), +150 N step:", file=out)
    print("| q_position | q_integral | peak mm | from 0.5 s after mm | max abs u V |", file=out)
    print("|---|---|---|---|---|", file=out)
    res["lq"] = []
    for qy, qi in ((1e8, 1e8), (1e9, 1e9), (3e9, 3e9), (1e10, 1e10), (1e11, 1e11)):
        pk, after, umax = lq_load_step_bound(b, op, qy, qi, 150.0)
        res["lq"].append((qy, qi, pk, after, umax))
        print(f"| {qy:.0e} | {qi:.0e} | {pk*1e3:.2f} | {after*1e3:.3f} | {umax:.2f} |", file=out)
    lo, hi = math.log(1e8), math.log(1e9)          # the weight whose command peaks at u_max
    u_max = cfg["limits"]["u_max"]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if lq_load_step_bound(b, op, math.exp(mid), math.exp(mid), 150.0)[2] < u_max:
            lo = mid
        else:
            hi = mid
    q10 = math.exp(lo)
    pk, after, umax = lq_load_step_bound(b, op, q10, q10, 150.0)
    res["lq_at_u_max"] = (q10, pk, umax)
    print(f"| {q10:.3g} (its command peaks at u_max) | {q10:.3g} | {pk*1e3:.2f} | {after*1e3:.3f} | {umax:.2f} |", file=out)
    print("\ncascade (inner force loop u = k_p (F_ref - S dp), outer F_ref = -(k y + k_i int y)), +150 N step:",
          file=out)
    print("| inner crossover Hz | k / k_air | integral corner Hz | k_d N s/m | stable | PM deg | peak mm | from 0.5 s mm |",
          file=out)
    print("|---|---|---|---|---|---|---|---|", file=out)
    Pn = plant_discrete(b, op)
    res["cascade"] = []
    for fi, kr, fint, kd in ((10, 0.9, 2.0, 0.0), (15, 0.9, 2.0, 0.0), (20, 0.9, 2.0, 0.0), (15, 0.5, 2.0, 0.0),
                             (15, 1.5, 2.0, 0.0), (30, 0.9, 2.0, 0.0), (15, 0.9, 2.0, 100.0), (10, 0.9, 2.0, 100.0),
                             (10, 0.9, 2.0, 300.0), (10, 0.9, 2.0, 700.0)):
        k_p = 2 * math.pi * fi / valve_flow_gain(b, op)
        C = cascade_controller(b, op, k_p, kr * k_air, kd, kr * k_air * 2 * math.pi * fint)
        r = analyse_loop(Pn, C)
        if r.stable:
            t, y = load_step_response(b, op, C, 150.0, 3.0)
            pk, after = float(np.abs(y).max()), float(np.abs(y[t >= 0.5]).max())
        else:
            pk = after = math.nan
        res["cascade"].append((fi, kr, fint, kd, r.stable, r.phase_margin_deg, pk, after))
        print(f"| {fi} | {kr:g} | {fint:g} | {kd:g} | {'yes' if r.stable else 'NO (' + format(r.unstable_pole_hz, '.0f') + ' Hz)'} | "
              f"{_fmt(r.phase_margin_deg, '.1f') if r.stable else '-'} | {mm_(pk)} | {mm_(after)} |", file=out)
    return res


def mm_(x):
    return "-" if not math.isfinite(x) else f"{x*1e3:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", metavar="FILE",
                    help="repeatable, merged in order; default configs/twin.yaml + configs/twin-tuned.yaml "
                         "(setting G; configs/sim.yaml is the force cascade now: research/loaded_loop.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--load", type=float, default=0.0, help="external force at the operating point, N")
    a = ap.parse_args(argv)
    report(load_config(a.config or ["configs/twin.yaml", "configs/twin-tuned.yaml"], a.set), load=a.load)
    return 0


if __name__ == "__main__":
    sys.exit(main())

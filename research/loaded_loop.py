#!/usr/bin/env python3
r"""The force cascade's loop on the twin WITH its load actuator (issue 27 item 3), linearised.

Extends research/loop_analysis.py (whose pieces it uses: the main chambers, the spool, the
link's delays, the zero-order hold, :func:`loop_analysis.analyse_loop`) by the second actuator
of ``plant.load_actuator: pid_cylinder`` (epneu_rt/sim/load.py) and by the force cascade's
own controller (epneu_rt/control/cascade.py with the Kalman estimator), both linear:

* **The load cylinder on the carriage**: its rod's mass on the carriage's
  (M_c = plant.mass + rod_mass), and its force F_L (towards -y, eq. (1)'s F_ext) with
  dF_L/dt = g c + K_L v (g = force_per_volt_s, K_L = its air spring ``stiffness``), the valve
  opening c first order at valve_bandwidth_hz, c_cmd = kp (F_ref - F_L) + ki int(F_ref - F_L)
  (the vendor PI; kd = 0). Below the PI's crossover (kp g = 24.9 rad/s, 4 Hz) the PI takes the
  air spring away (F_L follows F_ref whatever y does); above it the carriage carries
  K_L on top of the main chambers' K_air: the loop's mode sees K_air + K_L.
* **The cascade after tF at a constant reference** (desired motion at rest, no friction
  flip: a reversal is not small-signal): the Kalman filter's steady-state correct/predict
  (its own Ad, K), P_d = M (-k_p e - k_d v_hat) + F_hat, rate = k_f (P_d - P_hat),
  u = (rate / M - psi) / phi with psi the chambers' leak at the operating point (keep: the
  air-spring part cancels, v_d = 0). Checked against ``build_controller(cfg)`` stepped with
  small measurement perturbations (research/tests/test_loaded_loop.py).

The seals' Coulomb friction is not in it (the carriage sliding), nor the valve's dead band.

    .venv/bin/python research/loaded_loop.py --config CFG [--set KEY=VALUE ...]

prints the configured cascade's margins and least damped modes with and without the load
cylinder, the placement told x K_L of the load cylinder's air spring
(x = 0 ... 1), and a lower force bandwidth instead; then (``--notch-only``: alone) round 6c's
table: a notch on the force error (epneu_rt/control/shaping.py) centred on the carriage's mode
on both air springs (:func:`carriage_mode_hz`), width x depth, over the family (the load
cylinder's stiffness +-30 %, the spool 45-90 Hz, and without the load cylinder): stability,
the |S| peak (:func:`sensitivity_peak`), the mode's damping, the notch's lag at 7 / 15 Hz and
the predicted line, |u / F_c| at 36.2 Hz for a force on the carriage (:func:`command_per_force`).
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import control as ct

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import loop_analysis as la  # noqa: E402


@dataclass(frozen=True)
class LoadCylinder:
    """``plant.load_actuator`` (pid_cylinder) as the linear model sees it (SI; kd = 0)."""

    kp: float = 0.0086                 # V/N
    ki: float = 0.043                  # V/(N s)
    gain: float = 2900.0               # force_per_volt_s, N/s per V
    stiffness: float = 71500.0         # N/m
    valve_hz: float = 60.0             # first-order valve; 0 = none
    rod_mass: float = 0.6              # kg

    @classmethod
    def from_section(cls, s) -> "LoadCylinder":
        return cls(kp=s["kp"], ki=s["ki"], gain=s["force_per_volt_s"], stiffness=s["stiffness"],
                   valve_hz=s["valve_bandwidth_hz"], rod_mass=s["rod_mass"])


def plant_continuous_loaded(bench: la.Bench, op: la.OperatingPoint, load: LoadCylinder | None,
                            carriage_force: bool = False) -> ct.StateSpace:
    """Eq. (1) linearised with the load cylinder on the carriage: inputs (opening V, F_ref N),
    outputs (y, p_P, p_N). States (y, v, p_P, p_N[, F_L, c, int e]). ``load`` None: the exact
    F_ext (F_ref is the force itself), the carriage's mass alone. ``carriage_force``: a third
    input, a force on the carriage towards -y (N; what the seals' stick-slip is to the loop)."""
    S = bench.area
    base = la.plant_continuous(bench, op, with_load=True)
    if load is None:
        if carriage_force:
            B = np.hstack([base.B, base.B[:, 1:]])
            return ct.ss(base.A, B, base.C, np.zeros((3, 3)))
        return base
    M = bench.mass + load.rod_mass
    A4 = np.array(base.A, dtype=float)
    A4[1, 1] = -bench.friction / M
    A4[1, 2], A4[1, 3] = S / M, -S / M
    n = 7
    A = np.zeros((n, n))
    A[:4, :4] = A4
    A[1, 4] = -1.0 / M                         # F_L pushes towards -y
    A[4, 1] = load.stiffness                   # dF_L/dt = g c + K_L v
    A[4, 5] = load.gain
    wv = 2.0 * math.pi * load.valve_hz
    # c' = wv (kp (F_ref - F_L) + ki I - c), I' = F_ref - F_L  (no valve lag: c = the command,
    # approximated by a valve 100 times faster than the loop period, so the states stay)
    wv = wv if wv > 0.0 else 2.0 * math.pi * 1e5
    A[5, 4], A[5, 5], A[5, 6] = -wv * load.kp, -wv, wv * load.ki
    A[6, 4] = -1.0
    B = np.zeros((n, 3 if carriage_force else 2))
    B[:4, 0] = np.asarray(base.B)[:, 0]
    B[5, 1] = wv * load.kp
    B[6, 1] = 1.0
    if carriage_force:
        B[1, 2] = -1.0 / M
    C = np.zeros((3, n))
    C[0, 0] = C[1, 2] = C[2, 3] = 1.0
    if carriage_force:
        return ct.ss(A, B, C, np.zeros((3, 3)))
    return ct.ss(A, B, C, np.zeros((3, 2)), inputs=["opening", "F_ref"], outputs=["y", "p_P", "p_N"])


def plant_discrete_loaded(bench: la.Bench, op: la.OperatingPoint, load: LoadCylinder | None,
                          carriage_force: bool = False) -> ct.StateSpace:
    """u (V, written) and F_ref (N, not delayed) [and the carriage force, N] -> (y, p_P, p_N) as
    read: command delay, ZOH, spool on u, the loaded plant, measurement delay."""
    sp = la.spool(bench)
    pc = plant_continuous_loaded(bench, op, load, carriage_force)
    n = sp.nstates
    if n:
        A = np.block([[sp.A, np.zeros((n, pc.nstates))], [pc.B[:, :1] @ sp.C, pc.A]])
        B = np.block([[sp.B, np.zeros((n, pc.ninputs - 1))], [pc.B[:, :1] @ sp.D, pc.B[:, 1:]]])
        C = np.hstack([np.zeros((3, n)), pc.C])
    else:
        A, B, C = pc.A, pc.B, pc.C
    disc = ct.c2d(ct.ss(A, B, C, np.zeros((3, pc.ninputs))), bench.period, "zoh")
    dc, dm = la.delay(bench.delay_command, bench.period, 1), la.delay(bench.delay_measurement, bench.period, 3)
    n_other = pc.ninputs - 1
    inp = ct.append(dc, ct.ss([], [], [], np.eye(n_other), bench.period))
    return ct.series(inp, disc, dm)


@dataclass(frozen=True)
class CascadeGains:
    """The cascade's linear law: k_f (1/s), k_p (1/s^2), k_d (1/s) from cascade_gains; the
    controller's mass M (kg); the Kalman filter's Ad (6x6) and K (6x2); the valve gain of the
    controller's model B = M phi (N/(s V)) and the chambers' leak in psi (d(M psi)/dp_P,
    d(M psi)/dp_N, N/(s Pa))."""

    period: float
    mass: float
    area: float
    k_f: float
    k_p: float
    k_d: float
    kalman_Ad: np.ndarray
    kalman_K: np.ndarray
    valve_gain: float
    leak_P: float
    leak_N: float


def cascade_gains_from_config(cfg, op: la.OperatingPoint, extra_stiffness: float = 0.0) -> CascadeGains:
    """The force cascade's linear gains for ``cfg`` at ``op``, through epneu-rt's own code
    (cascade_gains, the Kalman filter's gains, the controller's model). ``extra_stiffness``
    (N/m) is added to the air spring the placement is told (0: what arming does; a trial key
    controller.cascade.load_stiffness that did this in the daemon was measured and removed,
    docs/load_actuator.md)."""
    from epneu_rt.control.cascade import air_stiffness, cascade_gains
    from epneu_rt.control.kalman import KalmanEstimator
    from epneu_rt.control.model import BenchModel, BenchParams, controller_model_section
    from epneu_rt.control.params import section

    c = cfg["controller"]
    if c["kind"] != "force_cascade" or c["estimator"] != "kalman":
        raise ValueError("cascade_gains_from_config covers controller.kind force_cascade with the kalman estimator")
    params = section(c)
    cc = params.cascade
    if cc.force_integral_hz or cc.predict_s or cc.air_spring != "keep":
        raise ValueError("the linear law covers force_integral_hz 0, predict_s 0, air_spring keep")
    bp = BenchParams.from_config(controller_model_section(cfg["plant"], c["model"]))
    model = BenchModel(bp)
    T = 1.0 / cfg["loop"]["rate_hz"]
    est = KalmanEstimator.from_params(bp, params.kalman, T)
    Ad, Kk, _P = est._gains(T)
    K_air = air_stiffness(model, op.y, op.p_P, op.p_N)
    k_f, k_p, k_d, _k_i = cascade_gains(cc.force_bandwidth_hz, cc.position_pole_hz, cc.mode_damping,
                                        bp.mass, bp.friction, K_air + extra_stiffness, 0.0)
    M = bp.mass

    def Mpsi(pP, pN):
        return M * model.psi_phi(op.y, 0.0, pP, pN, 0.0, 0.0)[0]

    h = 1.0
    leak_P = (Mpsi(op.p_P + h, op.p_N) - Mpsi(op.p_P - h, op.p_N)) / (2 * h)
    leak_N = (Mpsi(op.p_P, op.p_N + h) - Mpsi(op.p_P, op.p_N - h)) / (2 * h)
    _, phi_p, phi_n = model.psi_phi(op.y, 0.0, op.p_P, op.p_N, 0.0, 0.0)
    return CascadeGains(period=T, mass=M, area=bp.area, k_f=k_f, k_p=k_p, k_d=k_d,
                        kalman_Ad=np.array(Ad), kalman_K=np.array(Kk),
                        valve_gain=M * 0.5 * (phi_p + phi_n), leak_P=leak_P, leak_N=leak_N)


def kalman_correction(g: CascadeGains) -> tuple:
    """The Kalman filter's correction as matrices: corrected estimate = Xc_x x + Xc_m m, with x
    its prior (y, v, P, dP, F, dF) and m the measured (y, p_P, p_N) deviations (it reads
    z = (y, S (p_P - p_N)))."""
    K, S = g.kalman_K, g.area
    Cm = np.zeros((2, 6))
    Cm[0, 0] = 1.0
    Cm[1, 2] = 1.0
    Zm = np.array([[1.0, 0.0, 0.0], [0.0, S, -S]])
    return np.eye(6) - K @ Cm, K @ Zm


def cascade_controller(g: CascadeGains, notch: tuple | None = None) -> ct.StateSpace:
    """The cascade after tF at a constant reference as a discrete LTI system (y, p_P, p_N)
    deviations -> u (V). States: the Kalman filter's prior (y, v, P, dP, F, dF)[, the notch's
    two]. ``notch``: the coefficients of epneu_rt.control.shaping.notch_coefficients, applied
    to the force error as ForceCascade does (controller.cascade.notch_hz > 0)."""
    Ad = g.kalman_Ad
    Xc_x, Xc_m = kalman_correction(g)
    A = Ad @ Xc_x
    B = Ad @ Xc_m
    M = g.mass
    # rate = k_f (M (-k_p y_hat - k_d v_hat) + F_hat - P_hat); u = (rate - M psi) / (M phi)
    w = np.array([-M * g.k_p, -M * g.k_d, -1.0, 0.0, 1.0, 0.0]) * g.k_f
    leak = np.array([0.0, g.leak_P, g.leak_N]) / g.valve_gain
    Cu = w @ Xc_x / g.valve_gain
    Du = w @ Xc_m / g.valve_gain
    if notch is not None:
        # the force error (the whole rate here: at rest there is no feed-forward) through the
        # notch before u = (rate - M psi) / (M phi)
        b0, b1, b2, a1, a2 = notch
        N = ct.ss(ct.tf([b0, b1, b2], [1.0, a1, a2], g.period))
        nc, nn = A.shape[0], N.nstates
        A = np.block([[A, np.zeros((nc, nn))], [N.B @ Cu[None, :], N.A]])
        B = np.vstack([B, N.B @ Du[None, :]])
        Cu = np.concatenate([(N.D @ Cu[None, :])[0], np.asarray(N.C)[0]])
        Du = (N.D @ Du[None, :])[0]
    return ct.ss(A, B, Cu[None, :], (Du - leak)[None, :], g.period, inputs=["y", "p_P", "p_N"], outputs=["u"])


def closed_loop(P2: ct.StateSpace, C: ct.StateSpace) -> ct.StateSpace:
    """The loop closed at u (u = C y), input F_ref, outputs (y, u): for the poles and a load
    step through the vendor PI."""
    Ap, Bu, Bf, Cp = P2.A, P2.B[:, :1], P2.B[:, 1:], P2.C
    Ac, Bc, Cc, Dc = C.A, C.B, C.C, C.D
    A = np.block([[Ap + Bu @ Dc @ Cp, Bu @ Cc], [Bc @ Cp, Ac]])
    B = np.vstack([Bf, np.zeros((Ac.shape[0], 1))])
    Cy = np.hstack([Cp[:1], np.zeros((1, Ac.shape[0]))])
    Cu = np.hstack([Dc @ Cp, Cc])
    return ct.ss(A, B, np.vstack([Cy, Cu]), np.zeros((2, 1)), P2.dt)


@dataclass
class LoadedReport:
    margins: la.LoopReport
    mode_hz: float               # the least damped oscillatory closed-loop pole's frequency
    mode_zeta: float             # and its damping ratio (negative: unstable)
    max_abs_pole: float


def analyse(P2: ct.StateSpace, C: ct.StateSpace, f_min_hz: float = 2.0) -> LoadedReport:
    """Margins at the valve command (F_ref input dropped) and the least damped oscillatory
    closed-loop pole above ``f_min_hz`` (frequency, damping ratio from its z-plane position)."""
    P = P2[:, 0]
    r = la.analyse_loop(P, C)
    poles = np.linalg.eigvals(closed_loop(P2, C).A)
    T = P2.dt
    best = (math.nan, math.inf)
    for z in poles:
        if abs(z) < 1e-9:
            continue
        s = np.log(z) / T
        f = abs(s.imag) / (2 * math.pi)
        if f < f_min_hz:
            continue
        zeta = -s.real / abs(s)
        if zeta < best[1]:
            best = (f, zeta)
    return LoadedReport(r, best[0], best[1], float(np.abs(poles).max()))


def load_bench(cfg):
    s = cfg["plant"]["load_actuator"]
    return LoadCylinder.from_section(s) if s["kind"] == "pid_cylinder" else None


def modes(P2: ct.StateSpace, C: ct.StateSpace, split_hz: float = 15.0) -> tuple:
    """The least damped closed-loop mode below and above ``split_hz`` (0.5 Hz up): ((f, zeta),
    (f, zeta)); below: the position loop's and the vendor PI's, above: the force loop's."""
    poles = np.linalg.eigvals(closed_loop(P2, C).A)
    s = np.log(poles[np.abs(poles) > 1e-9]) / P2.dt
    f = np.abs(s.imag) / (2 * math.pi)
    z = -s.real / np.abs(s)
    lo = [(fi, zi) for fi, zi in zip(f, z) if 0.5 < fi < split_hz]
    hi = [(fi, zi) for fi, zi in zip(f, z) if fi >= split_hz]
    pick = lambda xs: min(xs, key=lambda t: t[1]) if xs else (math.nan, math.nan)   # noqa: E731
    return pick(lo), pick(hi)


# --------------------------------------------------------------------------------------------
# round 6c: the notch on the force error at the carriage's mode (docs/control.md)
def carriage_mode_hz(k_air: float, k_load: float, mass: float) -> float:
    """The carriage's undamped mode on the chambers' air spring plus the load cylinder's (above
    its PI's crossover), Hz: sqrt((K_air + K_L) / M) / 2 pi. The notch's centre (the design
    rule): 30.1 Hz on the main job (71.7 + 71.5 kN/m, 3.4 + 0.6 kg)."""
    return math.sqrt((k_air + k_load) / mass) / (2.0 * math.pi)


def sensitivity_peak(P2: ct.StateSpace, C: ct.StateSpace, f_hz=None) -> tuple:
    """(max |S|, where in Hz) of S = 1 / (1 + L), L = -C P at the valve command: the inverse of
    the modulus margin (the smallest distance of L to -1), the one robustness figure that holds
    for a loop that crosses unity several times (its PM / GM pick one crossing)."""
    f = np.linspace(0.5, 0.49 / P2.dt, 2000) if f_hz is None else np.asarray(f_hz, dtype=float)
    z = np.exp(2j * np.pi * f * P2.dt)
    L = np.squeeze(la.loop_gain(P2[:, 0], C)(z))
    S = 1.0 / np.abs(1.0 + L)
    i = int(np.argmax(S))
    return float(S[i]), float(f[i])


def command_per_force(P3: ct.StateSpace, C: ct.StateSpace, f_hz) -> np.ndarray:
    """|u / F_c| (V/N) of the closed loop at ``f_hz``: the command's answer to a force on the
    carriage (input 2 of plant_discrete_loaded(..., carriage_force=True)), what the seals'
    stick-slip excites; its ratio with and without the notch is the predicted change of the line."""
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    z = np.exp(2j * np.pi * f * P3.dt)
    Pu = P3[:, 0](z)          # (3, 1, n) responses
    Pf = P3[:, 2](z)
    Cz = C(z)                 # (1, 3, n)
    out = np.empty(f.size)
    for k in range(f.size):
        c = np.asarray(Cz[..., k]).reshape(1, 3)
        pu = np.asarray(Pu[..., k]).reshape(3, 1)
        pf = np.asarray(Pf[..., k]).reshape(3, 1)
        out[k] = abs((c @ pf)[0, 0] / (1.0 - (c @ pu)[0, 0]))    # u = C y: positive feedback
    return out


def notch_lag_deg(notch: tuple, f_hz: float, period: float) -> float:
    """The notch's phase lag at ``f_hz`` (deg, > 0 a lag): what it costs the loop below its
    centre."""
    from epneu_rt.control.shaping import notch_response

    return -math.degrees(np.angle(notch_response(notch, f_hz, period)))


@dataclass
class FamilyRow:
    load_scale: float            # x the load cylinder's stiffness (None: no load cylinder)
    valve_hz: float
    stable: bool
    s_peak: float
    s_peak_hz: float
    mode_hz: float               # least damped mode >= 15 Hz
    mode_zeta: float


def family(cfg, notch: tuple | None, load_scales=(0.7, 1.0, 1.3), valve_hz=(45.0, 60.0, 90.0),
           without_load: bool = True) -> list:
    """The configured cascade (with ``notch``) over the load cylinder's stiffness x load_scales
    (it follows its pressures) and the spool's bandwidth (the bench family's 45-90 Hz), and
    without the load cylinder: stability, |S| peak, the least damped mode above 15 Hz."""
    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    lc = load_bench(cfg) or LoadCylinder()
    C = cascade_controller(cascade_gains_from_config(cfg, op), notch)
    rows = []
    scales = list(load_scales) + ([None] if without_load else [])
    for x in scales:
        for vh in valve_hz:
            P2 = plant_discrete_loaded(replace(b, valve_hz=vh), op, None if x is None else replace(lc, stiffness=x * lc.stiffness))
            st = bool(np.abs(np.linalg.eigvals(closed_loop(P2, C).A)).max() < 1.0)
            sp, spf = sensitivity_peak(P2, C)
            _lo, hi = modes(P2, C)
            rows.append(FamilyRow(x, vh, st, sp, spf, hi[0], hi[1]))
    return rows


def notch_from_rule(cfg, width: float, depth: float) -> tuple:
    """(centre Hz, coefficients): the notch centred on :func:`carriage_mode_hz` at the operating
    point (the controller's mass, the chambers' air spring, the load cylinder's data)."""
    from epneu_rt.control.shaping import notch_coefficients

    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    lc = load_bench(cfg) or LoadCylinder()
    g = cascade_gains_from_config(cfg, op)
    f0 = carriage_mode_hz(la.air_spring_stiffness(b, op), lc.stiffness, g.mass)
    return f0, notch_coefficients(f0, width, depth, g.period)


def notch_report(cfg, out=sys.stdout, widths=(0.8, 1.2, 1.6, 2.0), depths=(0.2, 0.35, 0.5)) -> dict:
    """Round 6c's tables: the notch at the carriage's mode, width x depth, over the family;
    the predicted line (|u / F_c| at 36.2 Hz, the measured line, and the band 20-45 Hz)."""
    from epneu_rt.control.shaping import notch_coefficients

    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    lc = load_bench(cfg) or LoadCylinder()
    g = cascade_gains_from_config(cfg, op)
    f0, _ = notch_from_rule(cfg, 1.0, 0.0)
    k_air = la.air_spring_stiffness(b, op)
    spread = [carriage_mode_hz(k_air, x * lc.stiffness, g.mass) for x in (0.7, 1.3)]
    print(f"\nround 6c: the notch on the force error at the carriage's mode sqrt((K_air + K_L)/M)/2pi = "
          f"{f0:.1f} Hz ({spread[0]:.1f}-{spread[1]:.1f} Hz for K_L +-30 %; without the load cylinder "
          f"{carriage_mode_hz(k_air, 0.0, g.mass):.1f} Hz); family = K_L x 0.7 / 1 / 1.3 x spool 45 / 60 / 90 Hz, "
          f"and without the load cylinder (3 spools):", file=out)
    print("| width | depth | lag at 7 / 15 Hz deg | nominal: |S| max, mode >= 15 Hz Hz zeta | loaded family: all stable, "
          "|S| max, zeta min | no load cylinder: stable, |S| max | |u/F_c| at 36.2 Hz mV/N | 20-45 Hz mean mV/N |", file=out)
    print("|---|---|---|---|---|---|---|---|", file=out)
    P3 = plant_discrete_loaded(b, op, lc, carriage_force=True)
    band = np.linspace(20.0, 45.0, 51)
    res = {"f0": f0, "spread": spread, "rows": []}
    for w, d in [(None, None)] + [(w, d) for w in widths for d in depths]:
        notch = None if w is None else notch_coefficients(f0, w, d, g.period)
        rows = family(cfg, notch)
        nom = rows[4]
        loaded, bare = rows[:9], rows[9:]
        C = cascade_controller(g, notch)
        line = command_per_force(P3, C, [36.2])[0]
        bandm = float(np.mean(command_per_force(P3, C, band)))
        lag = (0.0, 0.0) if notch is None else (notch_lag_deg(notch, 7.0, g.period), notch_lag_deg(notch, 15.0, g.period))
        res["rows"].append((w, d, lag, nom, loaded, bare, line, bandm))
        print(f"| {'none' if w is None else f'{w:g}'} | {'' if d is None else f'{d:g}'} | {lag[0]:.1f} / {lag[1]:.1f} | "
              f"{nom.s_peak:.2f}, {nom.mode_hz:.1f} {nom.mode_zeta:.3f} | "
              f"{'yes' if all(r.stable for r in loaded) else 'NO'}, {max(r.s_peak for r in loaded):.2f}, "
              f"{min(r.mode_zeta for r in loaded):.3f} | {'yes' if all(r.stable for r in bare) else 'NO'}, "
              f"{max(r.s_peak for r in bare):.2f} | {1e3*line:.2f} | {1e3*bandm:.2f} |", file=out, flush=True)
    return res


def report(cfg, out=sys.stdout) -> dict:
    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    load = load_bench(cfg)
    lc = load or LoadCylinder()
    k_air = la.air_spring_stiffness(b, op)
    res = {"k_air": k_air, "k_load": lc.stiffness}
    print(f"operating point: mid-stroke, {op.p_P/1e5:.4f} bar; main air spring {k_air/1e3:.1f} kN/m, "
          f"load cylinder's {lc.stiffness/1e3:.1f} kN/m above its PI's crossover "
          f"({lc.kp*lc.gain:.1f} rad/s = {lc.kp*lc.gain/2/math.pi:.2f} Hz), carriage + rod "
          f"{b.mass:g} + {lc.rod_mass:g} kg", file=out)
    for K, M in ((k_air, b.mass), (k_air + lc.stiffness, b.mass + lc.rod_mass)):
        print(f"  carriage mode on {K/1e3:.1f} kN/m, {M:g} kg: {math.sqrt(K/M)/2/math.pi:.1f} Hz", file=out)
    cc = cfg["controller"]["cascade"]
    print(f"\nthe configuration's cascade ({cc['force_bandwidth_hz']:g} / {cc['position_pole_hz']:g} Hz, "
          f"zeta {cc['mode_damping']:g}, controller mass {cfg['controller']['model']['mass'] or b.mass:g} kg, "
          f"the placement told K_air alone):", file=out)
    print("| plant | stable | PM deg | GM dB | crossover Hz | least damped mode < 15 Hz: Hz, zeta | >= 15 Hz: Hz, zeta |",
          file=out)
    print("|---|---|---|---|---|---|---|", file=out)
    g = cascade_gains_from_config(cfg, op)
    C = cascade_controller(g)
    res["configured"] = {}
    for pname, ld in (("without the load cylinder (exact F_ext, the carriage alone)", None),
                      ("with the load cylinder (pid_cylinder)", lc)):
        P2 = plant_discrete_loaded(b, op, ld)
        m = la.analyse_loop(P2[:, 0], C)
        lo, hi = modes(P2, C)
        res["configured"][pname] = (m, lo, hi)
        print(f"| {pname} | {'yes' if m.stable else 'NO'} | {la._fmt(m.phase_margin_deg, '.1f')} | "
              f"{la._fmt(m.gain_margin_db, '.1f')} | {la._fmt(m.gain_crossover_hz, '.1f')} | "
              f"{lo[0]:.2f}, {lo[1]:.3f} | {hi[0]:.1f}, {hi[1]:.3f} |", file=out)
    print(f"\nthe load cylinder's air spring told to the placement (x K_L added to K_air), the loaded plant; "
          f"k_f, k_p unchanged (k_f = {g.k_f:.1f} 1/s, k_f M k_p = {g.k_f*g.mass*g.k_p:.3g} N/(m s)):", file=out)
    print("| x | told N/m | k_d 1/s | stable | PM deg | GM dB | mode < 15 Hz: Hz, zeta | mode >= 15 Hz: Hz, zeta |",
          file=out)
    print("|---|---|---|---|---|---|---|---|", file=out)
    P2 = plant_discrete_loaded(b, op, lc)
    res["told"] = []
    for x in (0.0, 0.25, 0.5, 0.75, 1.0):
        gx = cascade_gains_from_config(cfg, op, x * lc.stiffness)
        Cx = cascade_controller(gx)
        m = la.analyse_loop(P2[:, 0], Cx)
        lo, hi = modes(P2, Cx)
        res["told"].append((x, gx.k_d, m, lo, hi))
        print(f"| {x:g} | {x*lc.stiffness:.0f} | {gx.k_d:.1f} | {'yes' if m.stable else 'NO'} | "
              f"{la._fmt(m.phase_margin_deg, '.1f')} | {la._fmt(m.gain_margin_db, '.1f')} | {lo[0]:.2f}, {lo[1]:.3f} | "
              f"{hi[0]:.1f}, {hi[1]:.3f} |", file=out)
    print("\nthe force loop's bandwidth instead (K_air alone told, the loaded plant):", file=out)
    print("| force_bandwidth_hz | k_f M k_p N/(m s) | PM deg | GM dB | mode >= 15 Hz: Hz, zeta |", file=out)
    print("|---|---|---|---|---|", file=out)
    for fb in (15.0, 13.0, 12.0, 11.0):
        c2 = _with_keys(cfg, fb, cc["position_pole_hz"], cc["mode_damping"])
        gx = cascade_gains_from_config(c2, op, 0.0)
        Cx = cascade_controller(gx)
        m = la.analyse_loop(P2[:, 0], Cx)
        _lo, hi = modes(P2, Cx)
        print(f"| {fb:g} | {gx.k_f*gx.mass*gx.k_p:.3g} | {la._fmt(m.phase_margin_deg, '.1f')} | "
              f"{la._fmt(m.gain_margin_db, '.1f')} | {hi[0]:.1f}, {hi[1]:.3f} |", file=out)
    return res


def _with_keys(cfg, fb, fp, zeta):
    """cfg with the three placement keys replaced (a plain-dict copy)."""
    import copy

    c2 = copy.deepcopy(_plain(cfg))
    c2["controller"]["cascade"].update(force_bandwidth_hz=fb, position_pole_hz=fp, mode_damping=zeta)
    return c2


def _plain(x):
    if isinstance(x, dict) or hasattr(x, "items"):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def position_per_load_reference(cfg, f_hz: float) -> float:
    """|y / F_ref| (m/N) of the configured cascade (its notch included when notch_hz > 0) on the
    loaded twin at ``f_hz``: the position's answer to the load's reference through the vendor
    PI and the load cylinder (issue 24's "200 N at 2 Hz" row, linear, no friction)."""
    from epneu_rt.control.shaping import notch_coefficients

    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    g = cascade_gains_from_config(cfg, op)
    c = cfg["controller"]["cascade"]
    notch = (notch_coefficients(c["notch_hz"], c["notch_width"], c["notch_depth"], g.period)
             if c["notch_hz"] > 0.0 else None)
    C = cascade_controller(g, notch)
    P = plant_discrete_loaded(b, op, load_bench(cfg))
    z = np.exp(2j * np.pi * f_hz * P.dt)
    pu = np.asarray(P[:, 0](z)).reshape(3, 1)
    pf = np.asarray(P[:, 1](z)).reshape(3, 1)
    cz = np.asarray(C(z)).reshape(1, 3)
    return float(abs((np.linalg.inv(np.eye(3) - pu @ cz) @ pf)[0, 0]))     # u = C y: positive feedback


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--notch-only", action="store_true", help="round 6c's notch tables alone")
    ap.add_argument("--load-response", type=float, metavar="HZ", default=None,
                    help="only |y/F_ref| at HZ (the position's answer to the load's reference)")
    a = ap.parse_args(argv)
    from epneu_rt import config

    cfg = config.load(a.config if len(a.config) > 1 else a.config[0], list(a.set))
    if a.load_response is not None:
        r = position_per_load_reference(cfg, a.load_response)
        print(f"|y/F_ref| at {a.load_response:g} Hz: {r * 1e6:.3f} um/N (200 N: {r * 200 * 1e3:.3f} mm)")
        return 0
    if not a.notch_only:
        report(cfg)
    notch_report(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())

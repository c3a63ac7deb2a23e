#!/usr/bin/env python3
r"""The force cascade with the measured load force fed forward (``controller.cascade.load_force:
measured``, issue 24 round 6a), linearised on the loaded twin.

Uses research/loaded_loop.py (the load cylinder on the carriage, the cascade's linear law, the
loop closed at u) and adds the load cell's path:

* **The measurement**: F_L (the load cylinder's force on the carriage, its air spring K_L v
  above its PI's crossover included) read with the measurement link's delay, like y and the
  pressures. With ``load=None`` (the exact F_ext, what research/control-targets' step rows
  run) the reading is the force input itself.
* **The controller**: the reading through the first-order low-pass
  F_lp,k = F_lp,k-1 + g (F_meas,k - F_lp,k-1), g = 1 - exp(-2 pi f_c T), the Kalman filter's
  prediction with F_lp as a known input (the columns of F in Ad: ``KalmanEstimator.step_known``),
  so its force state estimates the rest, and P_d = M (-k_p e - k_d v_hat) + F_rest + F_lp.
  f_c -> 0 is today's law (F_lp frozen, the rest holds it all); f_c -> inf the raw reading.

What feeding F_L forward does to the 36 Hz mode: F_L carries K_L y above the vendor PI's
crossover, so P_d carries it too and the force loop pushes against the load cylinder's spring:
within the force loop's bandwidth it takes K_L out of the carriage's stiffness, through the
path's lag (the link, the spool, the 15 Hz loop). The figures per corner f_c: stability, the
margins at the valve command, the least damped mode above 15 Hz, the peak of a +150 N step
(the exact F_ext: control-targets' rows) and of a 150 N step of the vendor PI's reference, and
the command's noise per N of white noise on the reading (the load cell's noise reaching u).

    .venv/bin/python research/loaded_loop_loadcell.py --config configs/sim.yaml
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

import control as ct

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import loaded_loop as ll  # noqa: E402
import loop_analysis as la  # noqa: E402

CORNERS_HZ = (0.0, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0, math.inf)


def plant_discrete_measured(bench: la.Bench, op: la.OperatingPoint, load: ll.LoadCylinder | None) -> ct.StateSpace:
    """:func:`loaded_loop.plant_discrete_loaded` with a fourth output, the load force as the
    load cell reads it (through the measurement delay): u (V), F_ref (N) -> (y, p_P, p_N, F_meas)."""
    sp = la.spool(bench)
    pc = ll.plant_continuous_loaded(bench, op, load)
    nx = pc.nstates
    Cf = np.zeros((1, nx))
    Df = np.zeros((1, 2))
    if load is None:
        Df[0, 1] = 1.0                 # the exact F_ext: the input itself
    else:
        Cf[0, 4] = 1.0                 # F_L, the state
    Cp = np.vstack([np.asarray(pc.C), Cf])
    Dp = np.vstack([np.zeros((3, 2)), Df])
    n = sp.nstates
    if n:
        A = np.block([[sp.A, np.zeros((n, nx))], [pc.B[:, :1] @ sp.C, pc.A]])
        B = np.block([[sp.B, np.zeros((n, 1))], [pc.B[:, :1] @ sp.D, pc.B[:, 1:]]])
        C = np.hstack([np.zeros((4, n)), Cp])
    else:
        A, B, C = pc.A, pc.B, Cp
    disc = ct.c2d(ct.ss(A, B, C, Dp), bench.period, "zoh")
    dc, dm = la.delay(bench.delay_command, bench.period, 1), la.delay(bench.delay_measurement, bench.period, 4)
    inp = ct.append(dc, ct.ss([], [], [], [[1.0]], bench.period))
    return ct.series(inp, disc, dm)


def filter_gain(corner_hz: float, period: float) -> float:
    """g of the discrete first-order low-pass at ``corner_hz`` (inf: 1, the raw reading; 0: 0)."""
    if math.isinf(corner_hz):
        return 1.0
    return 1.0 - math.exp(-2.0 * math.pi * corner_hz * period)


def cascade_controller_measured(g: ll.CascadeGains, gain: float) -> ct.StateSpace:
    """The cascade after tF at a constant reference with the load cell fed forward, discrete:
    (y, p_P, p_N, F_meas) deviations -> u (V). States: the Kalman prior (6) and F_lp,k-1.
    ``gain`` 0 is :func:`loaded_loop.cascade_controller` (F_lp stays 0) with one more state."""
    Ad = g.kalman_Ad
    Xc_x, Xc_m = ll.kalman_correction(g)
    bk = np.zeros(6)
    bk[0], bk[1] = Ad[0, 4], Ad[1, 4]       # the known force acts as a constant F over the step
    a = 1.0 - gain
    A = np.zeros((7, 7))
    A[:6, :6] = Ad @ Xc_x
    A[:6, 6] = bk * a
    A[6, 6] = a
    B = np.zeros((7, 4))
    B[:6, :3] = Ad @ Xc_m
    B[:6, 3] = bk * gain
    B[6, 3] = gain
    M = g.mass
    w = np.array([-M * g.k_p, -M * g.k_d, -1.0, 0.0, 1.0, 0.0]) * g.k_f
    Cu = np.zeros(7)
    Cu[:6] = w @ Xc_x
    Cu[6] = g.k_f * a
    Du = np.zeros(4)
    Du[:3] = w @ Xc_m - np.array([0.0, g.leak_P, g.leak_N])
    Du[3] = g.k_f * gain
    return ct.ss(A, B, (Cu / g.valve_gain)[None, :], (Du / g.valve_gain)[None, :], g.period,
                 inputs=["y", "p_P", "p_N", "F_meas"], outputs=["u"])


def closed_loop_noise(P2: ct.StateSpace, C: ct.StateSpace, channels=(3,)) -> ct.StateSpace:
    """The loop closed at u with noise inputs added to the controller's inputs ``channels``
    (0 y, 1 p_P, 2 p_N, 3 F_meas): one input per channel, outputs (y, u)."""
    Ap, Bu, Cp = P2.A, P2.B[:, :1], P2.C
    Ac, Bc, Cc, Dc = C.A, C.B, C.C, C.D
    A = np.block([[Ap + Bu @ Dc @ Cp, Bu @ Cc], [Bc @ Cp, Ac]])
    ch = list(channels)
    B = np.vstack([Bu @ Dc[:, ch], Bc[:, ch]])
    Cy = np.hstack([Cp[:1], np.zeros((1, Ac.shape[0]))])
    Cu = np.hstack([Dc @ Cp, Cc])
    return ct.ss(A, B, np.vstack([Cy, Cu]), np.vstack([np.zeros((1, len(ch))), Dc[:, ch]]), P2.dt)


def step_peak(cl: ct.StateSpace, force: float, seconds: float = 1.0) -> tuple:
    """(peak |y| m, |y| from 0.5 s after, peak |u| V) of a ``force`` step on the closed loop's
    input (:func:`loaded_loop.closed_loop`)."""
    n = int(round(seconds / cl.dt))
    r = ct.forced_response(cl, T=np.arange(n) * cl.dt, U=np.full(n, force))
    y, u = r.outputs[0], r.outputs[1]
    k = int(round(0.5 / cl.dt))
    return float(np.max(np.abs(y))), float(np.max(np.abs(y[k:]))), float(np.max(np.abs(u)))


def noise_gain(P2: ct.StateSpace, C: ct.StateSpace, channels=(3,)) -> float:
    """rms of u (V) per unit rms of white noise on each of the controller's inputs ``channels``
    (independent; default the load cell's reading, N): the discrete H2 norm."""
    cl = closed_loop_noise(P2, C, channels)
    A, B, Cu, Du = cl.A, cl.B, cl.C[1:2], cl.D[1:2]
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
        return math.inf
    # the sum of the squared impulse response (the least damped mode, zeta ~0.01 at 40 Hz,
    # has decayed by e^-25 in 10 s; a Lyapunov solve is ill-conditioned this near |z| = 1)
    total = float(np.sum(Du * Du))
    x = np.array(B, dtype=float)
    for _ in range(int(round(10.0 / cl.dt))):
        y = Cu @ x
        total += float(np.sum(y * y))
        x = A @ x
    return math.sqrt(total)


def today_controller(g: ll.CascadeGains) -> ct.StateSpace:
    """:func:`loaded_loop.cascade_controller` (load_force estimate) with the F_meas input unused."""
    C = ll.cascade_controller(g)
    return ct.ss(C.A, np.hstack([C.B, np.zeros((C.nstates, 1))]), C.C, np.hstack([C.D, [[0.0]]]), C.dt,
                 inputs=["y", "p_P", "p_N", "F_meas"], outputs=["u"])


def rows(cfg):
    """One row per corner: (f_c, g, report with the load cylinder, its modes, noise V/N,
    the exact-F_ext step peak/after/u, the vendor-PI step peak/after/u)."""
    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    lc = ll.load_bench(cfg) or ll.LoadCylinder()
    g = ll.cascade_gains_from_config(cfg, op)
    P_load = plant_discrete_measured(b, op, lc)
    P_exact = plant_discrete_measured(b, op, None)
    out = []
    for fc in CORNERS_HZ:
        gain = filter_gain(fc, g.period)
        C = today_controller(g) if fc == 0.0 else cascade_controller_measured(g, gain)
        m = la.analyse_loop(P_load[:, 0], C)
        lo, hi = ll.modes(P_load, C)
        noise = noise_gain(P_load, C)
        p_noise = noise_gain(P_load, C, (1, 2))
        exact = step_peak(ll.closed_loop(P_exact, C), 150.0)
        vendor = step_peak(ll.closed_loop(P_load, C), 150.0)
        out.append((fc, gain, m, lo, hi, noise, exact, vendor, p_noise))
    return out


def pick_corner(res, load_noise_n: float, pressure_noise_pa: float, share: float = 1.0) -> float:
    """The corner the analysis gives: every step towards the raw reading damps the 36-40 Hz
    mode more, widens the margins and lowers the step's peak (the load cylinder's air spring
    taken out through the force loop instead of through the Kalman's lag), so the only cost is
    the load cell's noise in the command. The highest corner of CORNERS_HZ (stable) whose
    load-cell noise in u is at most ``share`` of what the pressure sensors already put there
    (1: the load cell is not the noisiest sensor on the command; the two then add at most
    41 % in quadrature to the pressure sensors' 0.03-0.04 V)."""
    best = None
    for fc, _g, m, _lo, _hi, noise, _ex, _ve, p_noise in res:
        if fc == 0.0 or not m.stable:
            continue
        if noise * load_noise_n <= share * p_noise * pressure_noise_pa:
            best = fc
    return best


def report(cfg, out=sys.stdout, noise_n: float = 2.0):
    r_p = float(cfg["sensors"]["pressure_noise"])
    print("| f_c Hz | stable | PM deg | GM dB | mode < 15 Hz: Hz, zeta | mode >= 15 Hz: Hz, zeta | "
          f"u rms from {noise_n:g} N load-cell noise / from {r_p:g} Pa pressure noise, V | +150 N exact F_ext: peak / after 0.5 s mm, max u V | "
          "150 N PI reference step: peak mm |", file=out)
    print("|---|---|---|---|---|---|---|---|---|", file=out)
    res = rows(cfg)
    for fc, _g, m, lo, hi, noise, ex, ve, pn in res:
        print(f"| {'0 (today)' if fc == 0 else ('raw' if math.isinf(fc) else f'{fc:g}')} | "
              f"{'yes' if m.stable else 'NO'} | {la._fmt(m.phase_margin_deg, '.1f')} | {la._fmt(m.gain_margin_db, '.1f')} | "
              f"{lo[0]:.2f}, {lo[1]:.3f} | {hi[0]:.1f}, {hi[1]:.3f} | {noise * noise_n:.4f} / {pn * r_p:.4f} | "
              f"{ex[0]*1e3:.3f} / {ex[1]*1e3:.3f}, {ex[2]:.2f} | {ve[0]*1e3:.3f} |", file=out)
    fc = pick_corner(res, noise_n, r_p)
    print(f"\nthe corner: {fc:g} Hz (the highest whose {noise_n:g} N of load-cell noise puts no more into u than "
          f"the pressure sensors' {r_p:g} Pa do)", file=out)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--noise", type=float, default=2.0, help="the load cell's noise, N rms (for the u column)")
    a = ap.parse_args(argv)
    from epneu_rt import config

    cfg = config.load(a.config if len(a.config) > 1 else a.config[0], list(a.set))
    if cfg["controller"]["cascade"]["notch_hz"] > 0.0:
        # the linear model here has no notch (round 6c came after): refuse, not mislead
        print("loaded_loop_loadcell: controller.cascade.notch_hz > 0 is not in this model; "
              "add --set controller.cascade.notch_hz=0 (the main job before round 6c)", file=sys.stderr)
        return 2
    report(cfg, noise_n=a.noise)
    return 0


if __name__ == "__main__":
    sys.exit(main())

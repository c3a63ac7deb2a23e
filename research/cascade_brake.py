#!/usr/bin/env python3
r"""A brake on the slide (issue 24 round 6d, docs/control.md "Round 6d: a brake on the slide"):
what a valve-level command opposing the slip velocity,

    dP/dt += -K_b (v_hat - v_d)       i.e.  u_b = -(K_b / B) (v_hat - v_d)    (B = 3140 N/(s V))

a virtual air spring of K_b N/m acting through the spool and the link only (not the 15 Hz force
loop), may be and may do. Two parts:

1. **As a continuous gain** (always on): the force cascade linearised after tF at rest
   (research/loaded_loop.py's ``cascade_controller``: the Kalman filter's own gains, the placed
   k_f, k_p, k_d) with the brake added to the force rate, on the discrete plant of
   research/loop_analysis.py (command link, ZOH, spool, eq. (1), measurement link), the main
   job's load cylinder on it or not. Two forms: the rate alone (-K_b v_hat), and the rate with its
   integral held in P_d (-K_b y_hat: what keeps the force loop from taking the brake back; the
   daemon's form). Margins (phase at the highest crossover, gain at the next phase crossover) and
   the least damped mode, over K_b and over the family's spool (45-90 Hz) and command delay (1-2).
2. **One slip** in research/cascade_breakaway_bound.py's path model (10 us steps: the link's
   cycle, the spool, dP/dt = B u - K_air v, the Stribeck curve on the carriage): P ramps at r to
   the breakaway; from the cycle the measured position (1 um, one cycle old) shows a slip, the
   command is the brake on the measured velocity (the backward difference of two measured
   positions, gated by |v| > the threshold: what the daemon's v_hat does in ~1 ms), bounded at
   |u_b| <= U_B V; the slip (travel until it sticks) against K_b.

3. **The choice**: gated, the brake acts only during a slide (~15 ms); the largest K_b whose
   loop grows its unstable mode at most x2 in that time (:func:`choose_k_b`).

Usage: research/cascade_brake.py [--part margins|slip|all] [--config C ...] (default the main
job, configs/sim.yaml). Needs python-control (``pip install -e '.[research]'``) for part 1.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import cascade_breakaway_bound as bb  # noqa: E402

K_BS = (0.0, 10e3, 20e3, 40e3, 70e3, 100e3, 150e3, 200e3, 300e3)    # N/m


# --------------------------------------------------------------------------------------------
# 1. the brake as a continuous gain
def brake_controller(g, k_b: float, hold_in_pd: bool):
    """loaded_loop's linear cascade (y, p_P, p_N) -> u with the brake added to the force rate:
    -K_b v_hat, and with ``hold_in_pd`` its integral -K_b y_hat in P_d too (through k_f)."""
    import control as ct
    import loaded_loop as ll

    Ad = g.kalman_Ad
    Xc_x, Xc_m = ll.kalman_correction(g)
    M = g.mass
    w = np.array([-M * g.k_p, -M * g.k_d, -1.0, 0.0, 1.0, 0.0]) * g.k_f
    w[1] -= k_b                       # the brake's rate, straight to the valve
    if hold_in_pd:
        w[0] -= g.k_f * k_b           # its integral held in P_d: the force loop does not undo it
    Cu = w @ Xc_x / g.valve_gain
    Du = (w @ Xc_m - np.array([0.0, g.leak_P, g.leak_N])) / g.valve_gain
    return ct.ss(Ad @ Xc_x, Ad @ Xc_m, Cu[None, :], Du[None, :], g.period,
                 inputs=["y", "p_P", "p_N"], outputs=["u"])


def brake_margins(cfg, k_b: float, hold_in_pd: bool, valve_hz=None, command_delay=None, loaded=True):
    """(LoopReport, least damped mode (Hz, zeta), max |pole|) of the cascade + brake K_b."""
    import loaded_loop as ll
    import loop_analysis as la

    b = la.bench_from_config(cfg)
    if valve_hz is not None:
        b = replace(b, valve_hz=valve_hz)
    if command_delay is not None:
        b = replace(b, delay_command=command_delay)
    op = la.operating_point(b, 0.0, 0.0)
    g = ll.cascade_gains_from_config(cfg, op)
    C = brake_controller(g, k_b, hold_in_pd)
    P2 = ll.plant_discrete_loaded(b, op, ll.load_bench(cfg) if loaded else None)
    r = ll.analyse(P2, C)
    return r.margins, (r.mode_hz, r.mode_zeta), r.max_abs_pole, g


def continuous_limit(cfg, hold_in_pd: bool, **kw) -> float:
    """The largest K_b (N/m) with the loop stable (bisection between 0 and 1e6)."""
    lo, hi = 0.0, 1e6
    if not brake_margins(cfg, 0.0, hold_in_pd, **kw)[0].stable:
        return math.nan
    if brake_margins(cfg, hi, hold_in_pd, **kw)[0].stable:
        return hi
    for _ in range(24):
        mid = 0.5 * (lo + hi)
        if brake_margins(cfg, mid, hold_in_pd, **kw)[0].stable:
            lo = mid
        else:
            hi = mid
    return lo


def report_margins(cfg, out=sys.stdout):
    import loop_analysis as la

    print("## 1. the brake as a continuous gain (cascade after tF at rest, linearised)", file=out)
    for loaded in (True, False):
        print(f"\n### {'with' if loaded else 'without'} the load cylinder (the configuration's valve, "
              f"{cfg['plant']['valve']['bandwidth_hz']:g} Hz, command delay {cfg['sim']['delay_cycles']['command']})",
              file=out)
        print("| K_b kN/m | form | stable | PM deg | GM dB | crossover Hz | least damped mode Hz, zeta | max abs pole |",
              file=out)
        print("|---|---|---|---|---|---|---|---|", file=out)
        for hold in (False, True):
            for k_b in K_BS:
                m, (f, z), pmax, _g = brake_margins(cfg, k_b, hold, loaded=loaded)
                print(f"| {k_b / 1e3:g} | {'rate + held in P_d' if hold else 'rate alone'} | "
                      f"{'yes' if m.stable else 'NO'} | {la._fmt(m.phase_margin_deg, '.1f')} | "
                      f"{la._fmt(m.gain_margin_db, '.1f')} | {la._fmt(m.gain_crossover_hz, '.1f')} | "
                      f"{f:.1f}, {z:.3f} | {pmax:.4f} |", file=out)
    print("\n### the largest stable continuous K_b (kN/m) over the family's valve and link "
          "(with the load cylinder)", file=out)
    print("| spool Hz | command delay | rate alone | rate + held in P_d |", file=out)
    print("|---|---|---|---|", file=out)
    res = {}
    for hz in (45.0, 60.0, 90.0):
        for dc in (1, 2):
            a = continuous_limit(cfg, False, valve_hz=hz, command_delay=dc)
            h = continuous_limit(cfg, True, valve_hz=hz, command_delay=dc)
            res[(hz, dc)] = (a, h)
            print(f"| {hz:g} | {dc} | {a / 1e3:.1f} | {h / 1e3:.1f} |", file=out, flush=True)
    return res


# --------------------------------------------------------------------------------------------
# 2. one slip in the bound's path model
def brake_commands(k_b: float, threshold: float, u_limit: float, b_valve: float = bb.B_VALVE):
    """The commands of one breakaway: the ramp (None) until the measured position shows a slip
    (|v_meas| > threshold, v_meas the backward difference of the measured positions), then the
    brake u = -(k_b / B) v_meas bounded at u_limit while the slip lasts, 0 after (the loop
    stops pushing: the bound's ``held``)."""
    def cmd(k, P_meas, x_meas, state):
        x_prev = state.get("x_prev", x_meas)
        state["x_prev"] = x_meas
        v = (x_meas - x_prev) / bb.T
        if x_meas > 0.0:
            state["moved"] = True
        if not state.get("moved"):
            return None
        if k_b > 0.0 and abs(v) > threshold:
            u = -(k_b / b_valve) * v
            return max(-u_limit, min(u_limit, u))
        return 0.0
    return cmd


def one_slip(Fc, Fs, vs, k_air, r, k_b, threshold=0.01, u_limit=3.0, mass=bb.M):
    """The slip (m) of one breakaway with the brake (k_b N/m, 0 = none)."""
    old = bb.M
    bb.M = mass
    try:
        slip, _tb, _peak, _re = bb.breakaway(Fc, Fs, vs, k_air, r, brake_commands(k_b, threshold, u_limit))
    finally:
        bb.M = old
    return slip


CASES = {
    # name: (F_c, F_s, v_s, K_air, mass): the unloaded twin; the main job's plant (the carriage
    # plus the load's rod and seals, the load cylinder's air spring above its PI's 4 Hz)
    "twin (60/90 N, 10 mm/s, 71.7 kN/m, 3.4 kg)": (60.0, 90.0, 0.01, bb.K_AIR0, 3.4),
    "main job (75/105 N, 10 mm/s, 143.2 kN/m, 4.0 kg)": (75.0, 105.0, 0.01, bb.K_AIR0 + 71.5e3, 4.0),
}


def report_slip(out=sys.stdout, rates=(300.0, 1000.0), k_bs=K_BS, limits=(3.0, 10.0),
                thresholds=(0.002, 0.005, 0.01, 0.02)):
    print("\n## 2. one slip in the bound's path model (slip mm; brake on the measured velocity, "
          "threshold 5 mm/s unless said)", file=out)
    res = {}
    for name, (Fc, Fs, vs, k_air, mass) in CASES.items():
        print(f"\n### {name}", file=out)
        print("| K_b kN/m | " + " | ".join(f"r {r:g} N/s, |u_b| <= {u:g} V" for r in rates for u in limits)
              + " | r 300, 3 V, threshold " + " / ".join(f"{t * 1e3:g}" for t in thresholds) + " mm/s"
              + " | no lag: K_air + K_b from the breakaway, r 300 |", file=out)
        print("|---|" + "---|" * (len(rates) * len(limits) + 2), file=out)
        for k_b in k_bs:
            row = []
            for r in rates:
                for u in limits:
                    s = one_slip(Fc, Fs, vs, k_air, r, k_b, threshold=0.005, u_limit=u, mass=mass)
                    res[(name, k_b, r, u)] = s
                    row.append(f"{s * 1e3:.3f}")
            row.append(" / ".join(f"{one_slip(Fc, Fs, vs, k_air, 300.0, k_b, threshold=t, u_limit=3.0, mass=mass) * 1e3:.3f}"
                                  for t in thresholds))
            ideal = one_slip(Fc, Fs, vs, k_air + k_b, 300.0, 0.0, mass=mass)
            res[(name, k_b, "ideal")] = ideal
            row.append(f"{ideal * 1e3:.3f}")
            print(f"| {k_b / 1e3:g} | " + " | ".join(row) + " |", file=out, flush=True)
    return res


SLIDE_CYCLES = 15      # a tooth's slide lasts ~15 ms (docs/control.md, "Round 5"): the longest the gated brake acts
GROWTH_MAX = 2.0       # the unstable mode the brake makes while it acts may grow at most this much in a slide


def choose_k_b(cfg, out=sys.stdout):
    """The largest K_b of K_BS whose loop (the daemon's form: rate + held in P_d, the load
    cylinder on) grows its unstable mode by at most GROWTH_MAX over SLIDE_CYCLES: gated to the
    slide, the brake acts no longer than that, and at rest the loop is the placed one."""
    best = 0.0
    for k_b in K_BS:
        _m, _mode, pmax, _g = brake_margins(cfg, k_b, True, loaded=True)
        if pmax ** SLIDE_CYCLES <= GROWTH_MAX:
            best = k_b
    _m, _mode, pmax, _g = brake_margins(cfg, best, True, loaded=True)
    print(f"\n## 3. the choice: K_b = {best / 1e3:g} kN/m (max |pole| {pmax:.4f}: x{pmax ** SLIDE_CYCLES:.2f} "
          f"over a {SLIDE_CYCLES}-cycle slide, at most x{GROWTH_MAX:g})", file=out)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", default=[])
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--part", default="all", choices=["margins", "slip", "all"])
    a = ap.parse_args(argv)
    if a.part in ("margins", "all"):
        from epneu_rt import config

        files = a.config or [str(HERE.parent / "configs" / "sim.yaml")]
        cfg = config.load(files if len(files) > 1 else files[0], list(a.set))
        report_margins(cfg)
        choose_k_b(cfg)
    if a.part in ("slip", "all"):
        report_slip()
    return 0


if __name__ == "__main__":
    sys.exit(main())

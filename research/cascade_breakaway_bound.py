#!/usr/bin/env python3
"""The least slip a breakaway can have on this actuator path (issue 24 round 4, docs/control.md
"Round 4"): one breakaway of the carriage, alone, in a fine-step model of what lies between the
valve command and the seals:

    u (V, one value per 1 ms cycle) -> command link (1 cycle) -> spool (60 Hz, zeta 0.7)
      -> dP/dt = B x_spool - K_air v       (B = 3140 N/(s V), K_air the chambers' air spring)
      -> M dv/dt = P - F_f(v) - b_v v      (the twin's Stribeck curve: F_c + (F_s - F_c) e^{-(v/v_s)^2},
                                            stuck while |P| <= F_s; the load is a constant: 0 here)

The controller ramps P at a rate r towards the breakaway (u = r/B) and then fires one valve
pulse that takes the Stribeck drop out of P (u = -U for n cycles, B U n T ~ F_s - F_c), three
ways:

  (a) predicted: fired when its prediction of P, where the pulse will act, reaches the breakaway
      level it expects (F_s known to +-delta: the load's and F_s's uncertainty); the worst slip
      over a true level within +-delta of the expected one (the margin taken so that the
      piston does break loose at +delta);
  (b) detected: fired on the first cycle the measured position (1 um resolution, 1 cycle
      measurement delay) has moved by `--detect-um` (the drop then acts after the detection, the
      command link and the spool);
  (c) no pulse, the air spring raised: the mean pressure p_m of both chambers (K_air ~ p_m;
      the twin's one valve holds p_m at phi's root, 5.0157 bar; a second servo-distributor
      could hold more), with and without (b)'s pulse.

The slip is the carriage's travel from breakaway to where it sticks again (or its excursion
within 60 ms). The sawtooth after a reversal moves the carriage in such slips while the
reference walks on, so the error's sup is at least about half a slip (centred teeth), a whole
slip if the teeth start on the reference (the cascade's today: the error builds while stuck).

Usage: research/cascade_breakaway_bound.py [--coulomb 60] [--static 90] [--stribeck 0.01]
       [--family] (the family's drops 30/50/70 N, v_s 3/10/30 mm/s). numpy not needed.
"""
from __future__ import annotations

import argparse
import math

M, BV = 3.4, 50.0
B_VALVE = 3140.0       # N/(s V): S d(p_P - p_N)/dt per volt at 5.0157 bar, flow scale 0.1
K_AIR0 = 71.7e3        # N/m at 5.0157 bar, mid-stroke (docs/control.md, rule 1)
P_ROOT = 5.0157        # bar: the u = 0 equilibrium of one valve
T = 1e-3               # s: the loop period
H = 1e-5               # s: the fine step
WN, ZETA = 2 * math.pi * 60.0, 0.7
U_MAX = 10.0


def breakaway(Fc, Fs, vs, k_air, r, commands, p0_below=20.0, t_end=0.12, detect=None, pulse=None,
              x_res=1e-6):
    """One breakaway from rest. P starts p0_below under the true breakaway level Fs and the
    command is u = r/B until ``commands`` says otherwise: commands(k, P_meas_prev, x_meas_prev,
    state) -> u for cycle k or None (keep the ramp). Returns (slip m, time of breakaway s, peak P
    over Fs N, stuck again?)."""
    x = v = 0.0
    P = Fs - p0_below
    xs = r / B_VALVE               # spool settled on the ramp's command
    xsd = 0.0
    stuck = True
    direction = 1.0
    queue = [r / B_VALVE]          # the command link: one cycle
    t = 0.0
    k = 0
    t_break = None
    P_peak = P
    x_hist = [0.0, 0.0]            # measured position, one cycle old
    P_hist = [P, P]
    x_max = 0.0
    state = {}
    steps = int(round(T / H))
    while t < t_end:
        # controller at the start of cycle k sees the measurement of cycle k-1
        u = commands(k, P_hist[-2], x_hist[-2], state)
        if u is None:
            u = r / B_VALVE
        u = max(-U_MAX, min(U_MAX, u))
        queue.append(u)
        c = queue.pop(0)
        for _ in range(steps):
            dxsd = WN * WN * (c - xs) - 2 * ZETA * WN * xsd
            xs += H * xsd
            xsd += H * dxsd
            P += H * (B_VALVE * xs - k_air * v)
            if stuck:
                if P > Fs:
                    stuck = False
                    if t_break is None:
                        t_break = t
            else:
                Ff = direction * (Fc + (Fs - Fc) * math.exp(-(v / vs) ** 2))
                v += H * (P - Ff - BV * v) / M
                if v <= 0.0:
                    v = 0.0
                    if abs(P) <= Fs:
                        return x, t_break, P_peak - Fs, True
                x += H * v
                x_max = max(x_max, x)
            if P > P_peak and t_break is None:
                P_peak = P
            t += H
        k += 1
        x_hist.append(math.floor(x / x_res) * x_res)
        P_hist.append(P)
    return (x_max if t_break is not None else float("nan")), t_break, P_peak - Fs, False


def pulse_commands(fire, U, n):
    """u = -U for n cycles from the cycle `fire(k, P_meas, x_meas, state)` first says so, then 0."""
    def cmd(k, P_meas, x_meas, state):
        if "k0" not in state and fire(k, P_meas, x_meas, state):
            state["k0"] = k
        if "k0" in state:
            return -U if k - state["k0"] < n else 0.0
        return None
    return cmd


def lead_time():
    """The delay from a command to its force (s): the link's cycle, half the hold, and the
    spool's lag 2 zeta / w_n."""
    return T + T / 2 + 2 * ZETA / WN


def predicted(Fc, Fs, vs, k_air, r, delta, U, n, detect_m=None):
    """(a): the pulse fired when P_meas + r (measurement age + lead) reaches the expected level
    Fs_exp + margin; the slip's worst over a true level Fs_true = Fs_exp + [-delta, +delta], the
    margin the least that breaks the piston loose at +delta. (slip m, margin N) or None."""
    best = None
    lead = T + lead_time()
    for margin in [delta + m for m in (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0)]:
        worst = 0.0
        ok = True
        for err in (-delta, 0.0, delta):     # the true level against the expected one
            Fs_exp = Fs - err

            def fire(k, P_meas, x_meas, state, Fs_exp=Fs_exp):
                if detect_m is not None and x_meas >= detect_m:
                    return True     # (a) + (b): whichever comes first
                return P_meas + r * lead >= Fs_exp + margin

            slip, tb, _peak, _re = breakaway(Fc, Fs, vs, k_air, r, pulse_commands(fire, U, n))
            if tb is None:
                ok = False
                break
            worst = max(worst, slip)
        if ok:
            if best is None or worst < best[0]:
                best = (worst, margin)
            break   # the least margin that breaks loose at every level is the one to take
    return best


def detected(Fc, Fs, vs, k_air, r, detect_m, U, n):
    """(b): the pulse fired on the first cycle the measured position moved by detect_m."""
    def fire(k, P_meas, x_meas, state):
        return x_meas >= detect_m
    slip, tb, _peak, _re = breakaway(Fc, Fs, vs, k_air, r, pulse_commands(fire, U, n))
    return slip


def held(Fc, Fs, vs, k_air, r):
    """No pulse: the command goes to 0 at the breakaway (an ideal loop that stops pushing at
    once: the drop is taken only by the air spring)."""
    def cmd(k, P_meas, x_meas, state):
        if x_meas > 0.0:
            state["moved"] = True
        return 0.0 if state.get("moved") else None
    slip, tb, _peak, _re = breakaway(Fc, Fs, vs, k_air, r, cmd)
    return slip


def best_pulse(fn, drop, *args):
    """The least slip over pulse shapes (U V for n cycles, B U n T within 0.5-1.5 x the drop)."""
    best = None
    for U in (1.0, 2.0, 3.0, 5.0, 10.0):
        for frac in (0.5, 0.75, 1.0, 1.25, 1.5):
            n = max(1, int(round(frac * drop / (B_VALVE * U * T))))
            res = fn(*args, U, n)
            s = res[0] if isinstance(res, tuple) else res
            if res is None or s != s:
                continue
            if best is None or s < best[0]:
                best = (s, U, n, res)
    return best


def report(Fc, Fs, vs, rates=(250.0, 1000.0, 4000.0), deltas=(0.0, 2.0, 5.0, 10.0), detects=(1e-6, 2e-6, 5e-6),
           pressures=(5.0157, 6.0, 6.5)):
    drop = Fs - Fc
    print(f"\n== F_c {Fc:g} N, F_s {Fs:g} N (drop {drop:g} N), v_s {vs * 1e3:g} mm/s; lead {lead_time() * 1e3:.2f} ms")
    for r in rates:
        print(f"-- ramp to the breakaway at r = {r:g} N/s")
        print(f"   nothing takes the drop out (u -> 0 at breakaway, air spring {K_AIR0 / 1e3:.1f} kN/m): "
              f"slip {held(Fc, Fs, vs, K_AIR0, r) * 1e3:.3f} mm")
        for d in deltas:
            for det in (None, 2e-6):
                b = best_pulse(lambda *a: predicted(Fc, Fs, vs, K_AIR0, r, d, a[0], a[1], det), drop)
                if b:
                    how = "predicted" if det is None else "predicted or detected at 2 um"
                    print(f"   (a) {how}, level known to +-{d:g} N: worst slip {b[0] * 1e3:.3f} mm "
                          f"(pulse {-b[1]:g} V x {b[2]} ms, margin {b[3][1]:g} N; the final approach "
                          f"over 2 delta takes {2 * d / r * 1e3:.0f} ms)")
        for dm in detects:
            b = best_pulse(lambda *a: detected(Fc, Fs, vs, K_AIR0, r, dm, a[0], a[1]), drop)
            print(f"   (b) detected at {dm * 1e6:g} um moved: slip {b[0] * 1e3:.3f} mm (pulse {-b[1]:g} V x {b[2]} ms)")
        for p in pressures:
            k_air = K_AIR0 * p / P_ROOT
            b = best_pulse(lambda *a: detected(Fc, Fs, vs, k_air, r, 2e-6, a[0], a[1]), drop)
            print(f"   (c) mean pressure {p:g} bar (K_air {k_air / 1e3:.1f} kN/m): no pulse "
                  f"{held(Fc, Fs, vs, k_air, r) * 1e3:.3f} mm, (b) at 2 um {b[0] * 1e3:.3f} mm")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--coulomb", type=float, default=60.0)
    ap.add_argument("--static", type=float, default=90.0)
    ap.add_argument("--stribeck", type=float, default=0.01)
    ap.add_argument("--family", action="store_true", help="also the family's drops 30/50/70 N x v_s 3/30 mm/s")
    a = ap.parse_args(argv)
    report(a.coulomb, a.static, a.stribeck)
    if a.family:
        for drop in (30.0, 50.0, 70.0):
            for vs in (0.003, 0.03):
                report(60.0, 60.0 + drop, vs, rates=(2000.0,), deltas=(0.0, 5.0), detects=(2e-6,),
                       pressures=(5.0157, 6.5))


if __name__ == "__main__":
    main()

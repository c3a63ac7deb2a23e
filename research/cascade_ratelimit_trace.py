#!/usr/bin/env python3
"""The breakaways of the force cascade one by one (docs/control.md, "Round 5"): for each
breakaway the detector saw after t_from, its time, direction, the measured P then, the level
the rate limit predicted for it (NaN: none yet), P's rate over the 5 ms before it (N/s), the
cycles the rate was capped in the 50 ms before, and the true error then and 30 ms after.

Usage: research/cascade_ratelimit_trace.py [--base f.yaml ...] [--config overlay.yaml ...]
       [--set key=value ...] [--from T] [--duration D]
(the worktree's venv python, EPNEU_PURE_PYTHON=1 to trace an edited cascade.py)."""
import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from epneu_rt import config  # noqa: E402
from epneu_rt.control.controller import build_controller  # noqa: E402
from epneu_rt.simulate import simulate  # noqa: E402

TOOTH = 2e-3    # m: a slip shorter than this is a tooth of the sawtooth
ap = argparse.ArgumentParser()
ap.add_argument("--base", action="append", default=[])
ap.add_argument("--config", action="append", default=[])
ap.add_argument("--set", action="append", default=[])
ap.add_argument("--from", dest="t_from", type=float, default=0.0)
ap.add_argument("--duration", type=float, default=10.0)
a = ap.parse_args()
files = [os.path.join(ROOT, f) for f in (a.base or ["configs/sim.yaml"]) + a.config]
cfg = config.load(files, a.set, typed=False)
ctl = build_controller(cfg)
log = []
orig = ctl.step


def step(t, m):
    up, dn = ctl.level_up, ctl.level_down
    u = orig(t, m)
    log.append((t, ctl.P_hat, ctl.P_pred, ctl.P_d, ctl.breakaway_armed, ctl.rate_capped,
                up + ctl.F_load_slide, dn + ctl.F_load_slide, m.position, ctl.u_n * ctl.mass))
    return u


ctl.step = step
r = simulate(cfg, a.duration, controller=ctl)
s = r.col("sigma_true")
L = np.array(log, dtype=float)
t, P, armed, capped = L[:, 0], L[:, 1], L[:, 4], L[:, 5]
print(f"sup after tF {r.tracking['max_abs_sigma_after_tf'] * 1e3:.3f} mm; cycles capped {int(capped.sum())}")
print("    t s   dir   P N   level N   dP/dt 5ms N/s  asked N/s  capped/50ms  slip mm  e mm -> e+30ms mm")
rates, slips = [], []
for i in range(1, len(t)):
    if armed[i - 1] and not armed[i] and t[i] >= a.t_from:
        d = 1 if L[i, 8] > L[i - 1, 8] else -1
        level = L[i - 1, 6] if d > 0 else L[i - 1, 7]
        rate = (P[i] - P[max(i - 5, 0)]) / (t[i] - t[max(i - 5, 0)])
        j = min(i + 30, len(s) - 1)
        asked = float(np.mean(L[max(i - 5, 0):i, 9]))
        k = i
        while k < len(t) - 1 and not armed[k]:
            k += 1
        slip = abs(L[k, 8] - L[i - 1, 8])
        rates.append(abs(asked))
        slips.append(slip)
        print(f"{t[i]:7.3f} {'+' if d > 0 else '-':>4s} {P[i]:8.1f} {level:8.1f} {rate:10.0f} {asked:10.0f} "
              f"{int(capped[max(i - 50, 0):i].sum()):8d}   {slip * 1e3:6.3f}     {s[i] * 1e3:+.3f} -> {s[j] * 1e3:+.3f}")
teeth = [k for k, x in enumerate(slips) if x < TOOTH]   # not the long slides through a reversal
if teeth:
    r_t, s_t = [rates[k] for k in teeth], [slips[k] for k in teeth]
    print(f"{len(teeth)} breakaways with a slip under {TOOTH * 1e3:g} mm: |asked rate| median {np.median(r_t):.0f} N/s "
          f"(max {max(r_t):.0f}), slip median {np.median(s_t) * 1e3:.3f} mm (max {max(s_t) * 1e3:.3f})")

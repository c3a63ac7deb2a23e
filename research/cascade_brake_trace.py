#!/usr/bin/env python3
"""The slip brake at work (docs/control.md, "Round 6d"): one run of the force cascade in
simulated time, logging every cycle's true error, v_hat, v_d, whether the brake acts, its
force held in P_d and its rate; prints where the sup after tF is, how many cycles braked (after
tF), |v_hat| while the true position stands still (the threshold's noise floor), the brake's episodes (start, length, largest |v_hat - v_d|, the offset at the end), and
every --every'th cycle around the sup or --at (--window s either side).

Usage: research/cascade_brake_trace.py [--base f.yaml ...] [--config overlay.yaml ...]
       [--set key=value ...] [--window 0.1] [--every 2] [--episodes 30] [--at T]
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

ap = argparse.ArgumentParser()
ap.add_argument("--base", action="append", default=[])
ap.add_argument("--config", action="append", default=[])
ap.add_argument("--set", action="append", default=[])
ap.add_argument("--duration", type=float, default=10.0)
ap.add_argument("--window", type=float, default=0.1)
ap.add_argument("--every", type=int, default=2)
ap.add_argument("--episodes", type=int, default=30)
ap.add_argument("--at", type=float, default=None, help="centre of the listed window (default: the sup)")
a = ap.parse_args()
files = [os.path.join(ROOT, f) for f in (a.base or ["configs/sim.yaml"]) + a.config]
cfg = config.load(files, a.set, typed=False)
ctl = build_controller(cfg)
log = []
orig = ctl.step


def step(t, m):
    u = orig(t, m)
    log.append((t, ctl.v_hat, ctl.v_hat - ctl.sigma_dot + ctl.xs2, float(ctl.braking), ctl.brake_offset, ctl.brake_rate,
                ctl.P_hat, ctl.P_d, u, m.position))
    return u


ctl.step = step
r = simulate(cfg, a.duration, controller=ctl)
s = r.col("sigma_true")
t = r.col("t")
L = np.array(log, dtype=float)
n = min(len(L), len(s))
L, s, t = L[:n], s[:n], t[:n]
tf = r.design["tf"]
after = t >= tf
i_sup = int(np.argmax(np.where(after, np.abs(s), -1.0)))
br = L[:, 3] > 0.5
# the estimate's noise: |v_hat| where the true position stands still (this cycle and the next)
y = r.col("y_true")[:n]
still = np.zeros(n, dtype=bool)
still[1:-1] = (y[1:-1] == y[:-2]) & (y[1:-1] == y[2:])
still &= after
if still.any():
    q = [float(np.percentile(np.abs(L[still, 1]), p)) * 1e3 for p in (50, 99, 99.9, 100)]
    print(f"|v_hat| while the piston stands still after tF ({int(still.sum())} cycles): p50 {q[0]:.2f}, "
          f"p99 {q[1]:.2f}, p99.9 {q[2]:.2f}, max {q[3]:.2f} mm/s")
print(f"sup after tF {r.tracking['max_abs_sigma_after_tf'] * 1e3:.3f} mm at t = {t[i_sup]:.3f} s; "
      f"cycles braking after tF {int(br[after].sum())} of {int(after.sum())}")
eps = []
i = 0
while i < n:
    if br[i]:
        j = i
        while j < n and br[j]:
            j += 1
        slip = L[i:j, 1] - L[i:j, 2]
        eps.append((t[i], j - i, float(np.max(np.abs(slip))), L[j - 1, 4], s[i], s[min(j + 20, n - 1)]))
        i = j
    else:
        i += 1
eps_after = [e for e in eps if e[0] >= tf]
if eps_after:
    lens = [e[1] for e in eps_after]
    print(f"{len(eps_after)} episodes after tF: length median {np.median(lens):.0f} cycles (max {max(lens)}), "
          f"|v_hat - v_d| max median {np.median([e[2] for e in eps_after]) * 1e3:.1f} mm/s")
print("  start s  cycles  max|v-v_d| mm/s  offset at end N   e mm -> e 20 ms after")
for e in eps_after[:a.episodes]:
    print(f"{e[0]:8.3f} {e[1]:6d} {e[2] * 1e3:12.1f} {e[3]:14.1f}   {e[4] * 1e3:+.3f} -> {e[5] * 1e3:+.3f}")
print("\n     t s    e mm  v_hat mm/s  v_d mm/s  brake  offset N  rate N/s   P_hat N    P_d N     u V")
centre = t[i_sup] if a.at is None else a.at
lo, hi = centre - a.window, centre + a.window
for k in range(n):
    if lo <= t[k] <= hi and k % a.every == 0:
        print(f"{t[k]:8.3f} {s[k] * 1e3:+7.3f} {L[k, 1] * 1e3:+9.2f} {L[k, 2] * 1e3:+9.2f} {int(L[k, 3]):5d} "
              f"{L[k, 4]:9.1f} {L[k, 5]:9.0f} {L[k, 6]:9.1f} {L[k, 7]:8.1f} {L[k, 8]:+7.3f}")

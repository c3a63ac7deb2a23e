#!/usr/bin/env python3
"""The force cascade through a simulated stall, every cycle (issue 24 round 6b; docs/control.md,
"Round 6b: after a stall").

The daemon's loop in simulated time (the same Runtime, backend and world as ``epneu-run --fast``,
the stall injected as ``sim.faults`` kind stall: the loop's clock skips the cycles, the valves hold
the last command), the controller's signals and the plant's true state beside them:

    t       loop time (s)
    y e     the plant's true position (mm) and e_true = y_true - y_d (mm, y_d the desired motion)
    ê       the loop's own error y_hat - y_d (mm)
    v v̂     true and estimated velocity (mm/s)
    P P̂ Pd  true pneumatic force S (p_P - p_N), the Kalman's P_hat, the desired force P_d (N)
    F̂ Fx    F_hat and the true force the piston sees besides P and b_v v (load + seals, N)
    u       the command (V)

    .venv/bin/python research/stall_trace.py --start 3.0 --duration 0.02 [--from -0.005] [--to 0.15]
        [--every 1] [--set KEY=VALUE ...] [--config C ...]

``--summary``: only the decomposition figures (the error at the stall's end, the peak after it
and when, sup after tF). ``--oracle N``: from the gap on, for N cycles, the Kalman's state is set
to the plant's true one at the sample's time before each step (y, v, P, dP/dt = 0, F = P - b_v v
- M a), i.e. a perfect re-synchronisation: what is left is the motion during the stall and the
loop's answer to the true error (the floor of any estimator-side recovery).
"""
from __future__ import annotations

import argparse
import copy
import os

import numpy as np

from epneu_rt import config
from epneu_rt.assemble import build_backend, build_controller
from epneu_rt.runtime.loop import Runtime
from epneu_rt.runtime import metrics


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _path(p):
    """A configuration path as given, or relative to the repository (the tool runs from anywhere)."""
    return p if os.path.isabs(p) or os.path.exists(p) else os.path.join(ROOT, p)


class _Rec:
    """A recorder that keeps nothing but the faults (the tracer keeps the rows)."""

    def __init__(self):
        self.faults = []

    def record(self, row):
        pass

    def record_fault(self, t, kind, detail):
        self.faults.append((t, kind, detail))


def run(cfg_paths, sets, start, duration, oracle=0, estimator_class=None, before_step=None):
    """One run of the configuration with the stall; returns (rows as an array, columns, ctl).
    ``estimator_class``: f(the configured estimator's class) -> a subclass to use instead (a
    variant of its ``resync``, for studies); ``before_step``: f(ctl, t, m) called before every
    step (a study's change of the controller's attributes; if it returns a number, that command
    (V) is sent instead of the controller's)."""
    sets = list(sets) + [f"sim.faults=[{{kind: stall, start: {start}, duration: {duration}}}]"]
    cfg = config.load([_path(p) for p in cfg_paths], sets, typed=False)
    c = copy.deepcopy(dict(cfg))
    c["loop"] = dict(c["loop"], mode="fast")
    c["hal"] = dict(c["hal"], backend="sim")
    backend = build_backend(c)
    world = backend.world
    plant = world.plant
    base = type(build_controller(c))
    rows = []

    truth = {}      # loop time -> the plant's (y, v, P, F) then (F: what the piston sees besides P, b_v v)
    oracle_left = [0]

    class Traced(base):
        def step(self, t, m):
            P = plant.S * (plant.p_P - plant.p_N)
            fx = P - self.bv * plant.v - self.mass * plant.acceleration()
            truth[round(t, 6)] = (plant.y, plant.v, P, fx)
            if oracle:
                if self.t_prev is not None and t - self.t_prev > self._dt_max:
                    oracle_left[0] = oracle
                if oracle_left[0] > 0:
                    # the sample read is the plant now right after the gap (the simulated link
                    # hands the freshest content over), then one period old as usual
                    src = round(t if oracle_left[0] == oracle else t - self.period, 6)
                    ty, tv, tP, tF = truth[src]
                    self.estimator.x = [ty, tv, tP, 0.0, tF, 0.0]
                    oracle_left[0] -= 1
            forced = before_step(self, t, m) if before_step is not None else None
            u = base.step(self, t, m)
            if forced is not None:
                u = forced
                self.applied(u)
            y_d = self.y_ref + self.xs1
            rows.append((t, plant.y, plant.y - y_d, self.y_hat - y_d, plant.v, self.v_hat, P, self.P_hat,
                         self.P_d, self.F_hat, fx, u, self.y_ref))
            return u

    ctl = Traced.from_config(c)
    if estimator_class is not None:
        ctl.estimator = estimator_class(type(ctl.estimator))(c)
    runtime = Runtime(c, backend, ctl, recorder=_Rec())
    runtime.arm()
    try:
        runtime.run()
    finally:
        backend.close()
    cols = ("t", "y", "e", "e_hat", "v", "v_hat", "P", "P_hat", "P_d", "F_hat", "Fx", "u", "y_ref")
    return np.array(rows), cols, ctl


def summary(L, ctl, start, duration):
    t, y, yr, e = L[:, 0], L[:, 1], L[:, 12], L[:, 2]
    sig = y - yr
    after = t >= start + duration - 1e-9
    i0 = int(np.flatnonzero(after)[0])
    win = after & (t < start + duration + 0.3)
    k = int(np.argmax(np.abs(sig) * win))
    tr = metrics.tracking(t, sig, ctl.tf)
    j = int(np.argmax(np.abs(sig) * (t > ctl.tf)))
    before = (t < start) & (t > start - 0.1)
    return {"e_before_max_mm": 1e3 * np.abs(sig[before]).max(),
            "e_at_end_mm": 1e3 * e[i0], "v_err_at_end_mm_s": 1e3 * (L[i0, 5] - L[i0, 4]),
            "peak_mm": 1e3 * abs(sig[k]), "peak_at_s": t[k] - t[i0],
            "sup_after_tf_mm": 1e3 * tr["max_abs_sigma_after_tf"], "sup_at_s": t[j]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", default=None)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--start", type=float, default=3.0)
    ap.add_argument("--duration", type=float, default=0.02)
    ap.add_argument("--from", dest="t_from", type=float, default=-0.005, help="s relative to the stall's start")
    ap.add_argument("--to", dest="t_to", type=float, default=0.15, help="s relative to the stall's end")
    ap.add_argument("--every", type=int, default=1, help="print every n-th cycle")
    ap.add_argument("--summary", action="store_true")
    ap.add_argument("--oracle", type=int, default=0, metavar="N",
                    help="the Kalman's state set to the plant's true one (at the sample's time) for N cycles from the gap")
    a = ap.parse_args(argv)
    L, cols, ctl = run(a.config or ["configs/sim.yaml"], a.set, a.start, a.duration, a.oracle)
    s = summary(L, ctl, a.start, a.duration)
    print(" ".join(f"{k} {v:.4g}" for k, v in s.items()))
    if a.summary:
        return
    t = L[:, 0]
    sel = np.flatnonzero((t >= a.start + a.t_from - 1e-9) & (t <= a.start + a.duration + a.t_to + 1e-9))
    print("    t       y mm   e mm   ê mm   v mm/s  v̂ mm/s     P N    P̂ N   Pd N    F̂ N   Fx N    u V")
    for n, i in enumerate(sel):
        if n % a.every:
            continue
        r = L[i]
        print(f"{r[0]:.3f} {r[1]*1e3:7.3f} {r[2]*1e3:+6.3f} {r[3]*1e3:+6.3f} {r[4]*1e3:+7.2f} {r[5]*1e3:+7.2f} "
              f"{r[6]:7.1f} {r[7]:7.1f} {r[8]:7.1f} {r[9]:7.1f} {r[10]:7.1f} {r[11]:+6.3f}")


if __name__ == "__main__":
    main()

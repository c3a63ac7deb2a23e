#!/usr/bin/env python3
"""One family bench's friction calibration in-process, its slides laid open (issue 24).

For bench i of specs/bench-family.yaml (the draws research/cascade_family.py uses), run the
friction calibration as `epneu-calibrate --fast --friction --set disturbance=[]` does, then
print each slide's speed and friction force (median over the samples above min_speed, the
quantity fit_friction compares), a Coulomb + viscous line through all slide samples, and what
fit_friction returns or why it refuses.

Usage: research/family_calibration_probe.py --config configs/sim.yaml [--set K=V ...] BENCH ...
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "research"))
from cascade_family import benches  # noqa: E402

from epneu_rt import config as config_mod  # noqa: E402
from epneu_rt.calibrate.experiment import CalibrationSession  # noqa: E402
from epneu_rt.calibrate.fits import ChamberModel, Inconclusive, fit_friction  # noqa: E402
from epneu_rt.calibrate.staircase import Plan  # noqa: E402


def probe(i, bench, configs, extra):
    from scipy.signal import savgol_filter

    sets = [f"{k}={json.dumps(v.item() if hasattr(v, 'item') else v)}" for k, v in bench.items()]
    sets += ["disturbance=[]", "loop.mode=fast", "record.enabled=false", *extra]
    cfg = config_mod.load(configs, sets)
    plan = Plan()
    model = ChamberModel.from_config(cfg)
    s = CalibrationSession(cfg, plan, model, friction=True)
    run = s.execute()
    ctl = run.staircase
    fc, fs = bench["plant.coulomb_friction"], bench["plant.static_friction"]
    print(f"bench {i}: true F_c {fc:.1f} breakaway {max(fc, fs):.1f} (+ the load's seals), "
          f"completed {run.completed}, inconclusive {ctl.inconclusive}")
    rec = ctl.rec_friction
    if rec is None:
        return
    t, y, pP, pN = rec.arrays()
    dt = float(np.median(np.diff(t)))
    v = savgol_filter(y, 21, 3, deriv=1, delta=dt)
    a = savgol_filter(y, 21, 3, deriv=2, delta=dt)
    D = savgol_filter(model.S * (pP - pN), 21, 3)
    F = D - model.bv * v - model.M * a
    vs, Fs = [], []
    for seg in rec.spans:
        if seg.kind != "slide":
            continue
        idx = np.arange(seg.i0, seg.i1)
        sel = idx[seg.direction * v[idx] >= ctl.friction["min_speed"]]
        print(f"  slide {seg.direction:+.0f}: {len(idx)} samples, {len(sel)} above min_speed, "
              f"max speed {np.max(seg.direction * v[idx]):.4f} m/s"
              + (f", median speed {np.median(v[sel]):+.4f}, median F {np.median(F[sel]):+.1f} N" if len(sel) else ""))
        vs += list(v[sel])
        Fs += list(F[sel])
    if len(vs) > 10:
        vs, Fs = np.array(vs), np.array(Fs)
        A = np.column_stack([np.sign(vs), vs, np.ones_like(vs)])
        c, *_ = np.linalg.lstsq(A, Fs, rcond=None)
        print(f"  line: F = {c[0]:.1f} sign(v) + {c[1]:.1f} v + {c[2]:+.1f}  (N, N s/m)")
    try:
        ff = fit_friction(rec, model, ctl.friction["min_speed"])
        print(f"  fit_friction: static {ff.static_friction:.2f} Coulomb {ff.coulomb_friction:.2f} "
              f"external {ff.external_force:+.2f}; breakaway {[round(x, 1) for x in ff.breakaway]}, "
              f"sliding {[round(x, 1) for x in ff.sliding]}")
    except Inconclusive as exc:
        print(f"  fit_friction: inconclusive: {exc}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", required=True)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("bench", type=int, nargs="+")
    a = ap.parse_args(argv)
    bl, _ = benches(max(a.bench) + 1)
    for i in a.bench:
        probe(i, bl[i][1], [str(Path(c).resolve()) for c in a.config], a.set)
    return 0


if __name__ == "__main__":
    sys.exit(main())

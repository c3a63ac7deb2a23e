#!/usr/bin/env python3
"""Which benches of the family fail on the cascade, and what the failures follow (issue 24).

Reads the JSON of `research/cascade_family.py --json FILE` (rows, each bench's calibration or
its error, each bench's drawn keys) and prints: pass/fail and sup after tF against each drawn
parameter and the derived ones (the Stribeck peak F_s - F_c with F_s = max(breakaway, Coulomb)
as the twin takes it, the calibration's errors against the bench's true friction: the loaded
bench's true Coulomb is the draw + the load cylinder's seals), as Spearman's rho with sup (all
runs, sine, constant) and pass rates in quartile bins; calibrated against inconclusive; sine
against constant.

Usage: research/family_failures.py FILE.json [--seal 15]   (the load cylinder's seal_friction, N)
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
from scipy.stats import spearmanr

PASS = 5e-4


def load(path, seal):
    d = json.loads(open(path).read())
    benches = {int(k): v for k, v in d["benches"].items()}
    cal = {int(k): v for k, v in d["calibration"].items()}
    err = {int(k): v for k, v in d.get("calibration_error", {}).items()}
    rows = []
    for i, ref, rc, sup, stop in d["rows"]:
        b = benches[int(i)]
        fc, fs = b["plant.coulomb_friction"], b["plant.static_friction"]
        r = dict(b)
        r.update(bench=int(i), ref=ref, rc=rc, sup=sup, stop=stop, ok=(rc == 0 and sup <= PASS))
        r["peak F_s-F_c N"] = max(fs, fc) - fc
        r["calibrated"] = cal.get(int(i)) is not None
        r["cal_error"] = err.get(int(i), "")
        if r["calibrated"]:
            c_c, c_s = cal[int(i)]
            r["cal F_c - true N"] = c_c - (fc + seal)
            r["cal F_s - true N"] = c_s - (max(fs, fc) + seal)
            r["cal F_s - F_c N"] = c_s - c_c
        rows.append(r)
    return rows


def table(rows, key, label=None):
    sub = [r for r in rows if key in r and r[key] is not None and not (isinstance(r[key], float) and math.isnan(r[key]))]
    if len(sub) < 4:
        return
    x = np.array([float(r[key]) for r in sub])
    sup = np.array([r["sup"] for r in sub])
    rho = {}
    for ref in ("all", "sine", "constant"):
        m = np.array([ref == "all" or r["ref"] == ref for r in sub])
        rho[ref] = spearmanr(x[m], sup[m])[0] if m.sum() > 3 and len(set(x[m])) > 1 else float("nan")
    qs = np.unique(np.quantile(x, [0, 0.25, 0.5, 0.75, 1.0]))
    bins = []
    for lo, hi in zip(qs[:-1], qs[1:]):
        m = (x >= lo) & ((x <= hi) if hi == qs[-1] else (x < hi))
        ok = sum(r["ok"] for r, mm in zip(sub, m) if mm)
        bins.append(f"{lo:.4g}-{hi:.4g}: {ok}/{int(m.sum())}")
    print(f"{label or key:28s} rho all {rho['all']:+.2f} sine {rho['sine']:+.2f} constant {rho['constant']:+.2f} | "
          + "; ".join(bins))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("json")
    ap.add_argument("--seal", type=float, default=15.0)
    a = ap.parse_args(argv)
    rows = load(a.json, a.seal)
    n = len(rows)
    ok = sum(r["ok"] for r in rows)
    print(f"{ok}/{n} pass ({100.0 * ok / n:.1f} %), within 1 mm {sum(r['sup'] <= 1e-3 for r in rows)}/{n}, "
          f"worst {max(r['sup'] for r in rows) * 1e3:.3f} mm, faults {sum(r['rc'] != 0 for r in rows)}, "
          f"end stop {sum(bool(r['stop']) for r in rows)}")
    for ref in ("sine", "constant"):
        for calib in (True, False):
            rr = [r for r in rows if r["ref"] == ref and r["calibrated"] == calib]
            if rr:
                print(f"  {ref:8s} {'calibrated' if calib else 'inconclusive':12s} {sum(r['ok'] for r in rr)}/{len(rr)} pass, "
                      f"median sup {np.median([r['sup'] for r in rr]) * 1e3:.3f} mm, worst {max(r['sup'] for r in rr) * 1e3:.3f} mm")
    print("\nSpearman rho of each parameter with sup after tF; pass counts in quartile bins (all runs):")
    keys = [k for k in rows[0] if k.startswith(("plant.", "sim.", "controller."))]
    for k in keys + ["peak F_s-F_c N"]:
        table(rows, k)
    print("\nthe calibrated benches only:")
    for k in ["peak F_s-F_c N", "cal F_c - true N", "cal F_s - true N", "cal F_s - F_c N"]:
        table([r for r in rows if r["calibrated"]], k)
    for ref in ("sine", "constant"):
        print(f"\n{ref} only:")
        for k in keys + ["peak F_s-F_c N"]:
            table([r for r in rows if r["ref"] == ref], k)
    print("\nthe failures (bench, ref, sup mm, F_c, breakaway, peak, calibration):")
    for r in sorted((r for r in rows if not r["ok"]), key=lambda r: -r["sup"]):
        c = (f"cal F_c {r['cal F_c - true N']:+.1f} F_s {r['cal F_s - true N']:+.1f} vs true" if r["calibrated"]
             else "inconclusive: " + r["cal_error"].split("inconclusive: ")[-1][:60])
        print(f"  {r['bench']:3d} {r['ref']:8s} {r['sup'] * 1e3:.3f}  F_c {r['plant.coulomb_friction']:.1f} "
              f"F_s {r['plant.static_friction']:.1f} peak {r['peak F_s-F_c N']:.1f} tF {r['controller.tf']:.2f}  {c}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

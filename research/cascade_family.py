#!/usr/bin/env python3
"""The bench family with calibration in the workflow (issue 24 item 3): for each of the first N
benches of specs/bench-family.yaml (the same draws, seed and keys as `epneu-sweep`), run
`epneu-calibrate --fast --friction` on that bench's twin (load off, as docs/calibration.md asks),
then `epneu-run --fast` with the sine and the constant reference, the controller's friction
knowledge taken from that calibration only (controller.compensation.coulomb_friction,
static_friction), never from the bench's true values. A run passes as in the spec: exit 0 (no
fault, the supervisor on) and sup |sigma| after tF <= 0.5 mm.

Usage: research/cascade_family.py --config configs/sim.yaml --config configs/twin-cascade.yaml
           [--set KEY=VALUE ...] [--n 40] [--jobs 2] [--no-calibrate] [--json FILE]
           [--oracle-coulomb SEAL_N] [--coulomb-at-most-breakaway]
(--no-calibrate: the configuration's own compensation on every bench, for a controller that
uses none.) Run with the worktree's venv python.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
from epneu_rt.sweep import spec as sweep_spec  # noqa: E402

BIN = Path(sys.executable).parent
REFS = {"sine": "{kind: sine, amplitude: 0.04, omega: 1.0}", "constant": "{kind: constant, value: 0.04}"}


def benches(n):
    """The first n benches of specs/bench-family.yaml: [(index, {key: value})] and its overrides."""
    ls = sweep_spec.load(str(ROOT / "specs" / "bench-family.yaml"))
    draws = sweep_spec.draw_samples(ls.spec.draws)[:n]
    return list(enumerate(draws)), dict(ls.spec.overrides)


def _sets(d: dict) -> list:
    out = []
    for k, v in d.items():
        out += ["--set", f"{k}={json.dumps(v.item() if hasattr(v, 'item') else v)}"]
    return out


def calibrate(job):
    """epneu-calibrate on bench i's twin (simulated time, load off): (F_c, F_s) or an error."""
    i, bench, configs, workdir = job
    out = Path(workdir) / f"cal{i}.yaml"
    cmd = [str(BIN / "epneu-calibrate"), *sum((["--config", c] for c in configs), []), *_sets(bench),
           "--set", "disturbance=[]", "--fast", "--friction", "--quiet", "--output", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    if r.returncode != 0:
        return i, None, f"epneu-calibrate exit {r.returncode}: {r.stderr.strip()[-200:]}"
    comp = yaml.safe_load(out.read_text())["controller"]["compensation"]
    return i, (float(comp["coulomb_friction"]), float(comp["static_friction"])), ""


def run(job):
    i, ref, bench, configs, sets, workdir = job
    summ = Path(workdir) / f"run{i}_{ref}.json"
    cmd = [str(BIN / "epneu-run"), *sum((["--config", c] for c in configs), []), *_sets(bench),
           "--set", f"reference={REFS[ref]}", *sum((["--set", s] for s in sets), []),
           "--fast", "--quiet", "--no-record", "--summary", str(summ)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    try:
        s = json.loads(summ.read_text())
        sup = float(s["tracking"]["max_abs_sigma_after_tf"])
        stop = bool((s.get("backend") or {}).get("end_stop_hit"))
    except (OSError, ValueError, KeyError, TypeError):
        sup, stop = float("nan"), False
    return i, ref, r.returncode, sup, stop


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", required=True)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-calibrate", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--oracle-coulomb", type=float, metavar="SEAL_N",
                    help="DIAGNOSTIC ONLY, never a robustness figure: the controller's Coulomb is the bench's "
                         "true plant.coulomb_friction + SEAL_N (the load cylinder's seals) instead of the "
                         "calibrated sliding level (which carries the load PID's drag); F_s stays calibrated")
    ap.add_argument("--coulomb-at-most-breakaway", action="store_true",
                    help="the controller's Coulomb min(calibrated sliding level, calibrated breakaway): a "
                         "sliding level above the breakaway is the load PID's drag at the slide's speed, which "
                         "the seals do not have at a reversal (a rule on the calibration's own values)")
    a = ap.parse_args(argv)
    configs = [str(Path(c).resolve()) for c in a.config]
    bl, overrides = benches(a.n)
    with tempfile.TemporaryDirectory(prefix="cascade-family-") as wd, cf.ProcessPoolExecutor(min(a.jobs, 2)) as pool:
        cal, cal_err = {}, {}
        if not a.no_calibrate:
            for i, fs, err in pool.map(calibrate, [(i, b, configs, wd) for i, b in bl]):
                cal[i] = fs
                if err:
                    cal_err[i] = err
                    print(f"bench {i}: {err}", flush=True)
        jobs = []
        for i, b in bl:
            sets = [f"{k}={json.dumps(v)}" for k, v in overrides.items()] + list(a.set)
            if not a.no_calibrate:
                if cal.get(i) is None:
                    # friction not measured (e.g. no stiction to find): the user runs without
                    # the friction's values, so without the stick-aware flip
                    sets += ["controller.cascade.stick_velocity=0.0"]
                    for ref in REFS:
                        jobs.append((i, ref, b, configs, sets, wd))
                    continue
                F_c, F_s = cal[i]
                if a.coulomb_at_most_breakaway:
                    F_c = min(F_c, F_s)
                if a.oracle_coulomb is not None:
                    F_c = float(b["plant.coulomb_friction"]) + a.oracle_coulomb
                sets += [f"controller.compensation.coulomb_friction={F_c}",
                         f"controller.compensation.static_friction={F_s}"]
            for ref in REFS:
                jobs.append((i, ref, b, configs, sets, wd))
        rows = list(pool.map(run, jobs))
    n = len(rows)
    passed = [r for r in rows if r[2] == 0 and r[3] <= 5e-4]
    sups = [r[3] for r in rows]
    print(f"{len(passed)}/{n} pass ({100.0 * len(passed) / max(n, 1):.1f} %), "
          f"{100.0 * sum(s <= 1e-3 for s in sups) / max(n, 1):.1f} % within 1 mm, worst {max(sups) * 1e3:.2f} mm, "
          f"faults (exit != 0) {sum(r[2] != 0 for r in rows)}, end stop {sum(r[4] for r in rows)}, "
          f"benches whose friction calibration failed {sum(1 for i, _ in bl if not a.no_calibrate and cal.get(i) is None)}")
    for ref in REFS:
        rr = [r for r in rows if r[1] == ref]
        print(f"  {ref}: {sum(1 for r in rr if r[2] == 0 and r[3] <= 5e-4)}/{len(rr)} pass, worst "
              f"{max(r[3] for r in rr) * 1e3:.2f} mm")
    if a.json:
        Path(a.json).write_text(json.dumps(
            {"rows": rows, "calibration": cal, "calibration_error": cal_err,
             "benches": {i: {k: (v.item() if hasattr(v, "item") else v) for k, v in b.items()} for i, b in bl}},
            indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Issue 24's stall rows for one configuration, through `epneu-run --fast` (docs/control.md,
"Round 6b: after a stall"):

* the simulated stalls 5 / 10 / 20 ms at 3.0 / 3.6 / 5.5 s (`sim.faults` kind stall: the loop's
  clock skips the cycles, the valves hold the last command), sup |y - y_ref| after tF, with the
  supervisor on (must not fault) and off (must not reach the stroke end): research/control-targets'
  and specs/stalls.yaml's rows;
* tests/test_stall.py's 100 ms stall at 3 s: the excursion in the 0.5 s after it and the sup from
  1 s after it (from the log, read back);
* with --eight, the 8 cases (sine / constant x tF 2..5), sup after tF (no stall: the recovery must
  leave them as they are).

    .venv/bin/python research/stall_rows.py --config configs/sim.yaml [--set KEY=VALUE ...] [--eight] [--jobs 2]
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STALLS = [(d, t) for d in (0.005, 0.010, 0.020) for t in (3.0, 3.6, 5.5)]
REFS = {"sine": "{kind: sine, amplitude: 0.04, omega: 1.0}", "constant": "{kind: constant, value: 0.04}"}


def _exe() -> str:
    return os.path.join(os.path.dirname(sys.executable), "epneu-run")


def run_one(job):
    """(name, configs, sets, want_log) -> (name, summary dict or None, log path or None, stderr)."""
    name, configs, sets, want_log = job
    fd, summ = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    out = summ[:-5] + ".mcap"
    cmd = [_exe(), "--fast", "--summary", summ]
    for c in configs:
        cmd += ["--config", c]
    cmd += ["--output", out] if want_log else ["--no-record"]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    try:
        with open(summ) as f:
            s = json.load(f)
    except (OSError, ValueError):
        s = None
    os.unlink(summ)
    return name, s, (out if want_log else None), r.stderr


def _stall(d, t):
    return f"sim.faults=[{{kind: stall, start: {t}, duration: {d}}}]"


def jobs_for(configs, sets, eight: bool):
    jobs = []
    for safety in ("on", "off"):
        extra = [] if safety == "on" else ["safety.enabled=false"]
        for d, t in STALLS:
            jobs.append((f"stall {d * 1e3:g}ms at {t:g} safety {safety}", configs, sets + extra + [_stall(d, t)], False))
    jobs.append(("stall 100ms at 3", configs, sets + [_stall(0.1, 3.0), "loop.overrun_policy=count"], True))
    if eight:
        for ref in ("sine", "constant"):
            for tf in (2, 3, 4, 5):
                jobs.append((f"eight {ref} tF {tf}", configs, sets + [f"controller.tf={tf}", f"reference={REFS[ref]}"], False))
    return jobs


def _sup(s) -> float:
    return float("nan") if s is None else 1e3 * s["tracking"]["max_abs_sigma_after_tf"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", default=None)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--eight", action="store_true")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    configs = a.config or ["configs/sim.yaml"]
    jobs = jobs_for(configs, a.set, a.eight)
    with cf.ThreadPoolExecutor(max_workers=max(1, min(a.jobs, 2))) as ex:
        res = {name: (s, log, err) for name, s, log, err in ex.map(run_one, jobs)}
    print(f"configs {' '.join(configs)} sets {' '.join(a.set) or '-'}")
    for d in (0.005, 0.010, 0.020):
        cells = []
        for t in (3.0, 3.6, 5.5):
            on, _, _ = res[f"stall {d * 1e3:g}ms at {t:g} safety on"]
            off, _, _ = res[f"stall {d * 1e3:g}ms at {t:g} safety off"]
            faults = "none" if on is not None and not on["faults"] else "FAULT"
            stop = "END STOP" if off is None or off["backend"].get("end_stop_hit") else ""
            cells.append(f"{_sup(on):.3f}" + ("" if abs(_sup(on) - _sup(off)) < 5e-4 else f" (off {_sup(off):.3f})")
                         + ("" if faults == "none" else " " + faults) + (" " + stop if stop else ""))
        print(f"stall {d * 1e3:4.0f} ms at 3.0 / 3.6 / 5.5 s: sup after tF mm " + " / ".join(cells))
    s, log, err = res["stall 100ms at 3"]
    if s is None:
        print(f"stall 100 ms at 3 s: no summary: {err[-200:]}")
    else:
        from epneu_rt.record import read_cycles

        lg = read_cycles(log)
        t, e = lg.column("t"), np.abs(lg.column("y_true") - lg.column("y_ref"))
        print(f"stall 100 ms at 3 s: excursion 3.1-3.6 s {1e3 * e[(t >= 3.1) & (t < 3.6)].max():.3f} mm, "
              f"from 1 s after (t > 4.1 s) {1e3 * e[t > 4.1].max():.3f} mm, faults {s['faults'] or 'none'}, "
              f"end stop {s['backend'].get('end_stop_hit')}")
        os.unlink(log)
    if a.eight:
        for ref in ("sine", "constant"):
            vals = [_sup(res[f"eight {ref} tF {tf}"][0]) for tf in (2, 3, 4, 5)]
            print(f"eight {ref} tF 2 / 3 / 4 / 5: sup after tF mm " + " / ".join(f"{v:.3f}" for v in vals))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Probe a controller setting on configs/sim.yaml in simulated time (epneu_rt.simulate: the
daemon's loop on the sim backend, supervisor off), and print issue 24's figures for it:

* the 8 cases (tF 2..5 x {sine, constant}): sup |sigma| after tF, TV(u), u above 10 Hz rms after tF
* load steps +150 / +300 N at 4 s and 200 N at 2 Hz (sine reference): peak after 4 s, sup from 4.5 s
* simulated stalls 5/10/20 ms at 3.0, 3.6, 5.5 s
* other references

Usage: research/cascade_probe.py [--base file.yaml ...] [--config overlay.yaml ...] [--set key=value ...]
       [--only eight,quick,loads,stalls,refs]
(run with the worktree's venv python; EPNEU_PURE_PYTHON=1 while a hot module is being edited).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from epneu_rt import config  # noqa: E402
from epneu_rt.simulate import simulate  # noqa: E402

REFS = {"sine": "{kind: sine, amplitude: 0.04, omega: 1.0}", "constant": "{kind: constant, value: 0.04}"}
OTHER_REFS = {"0.02 sin 2t": "{kind: sine, amplitude: 0.02, omega: 2.0}",
              "0.06 sin 0.5t": "{kind: sine, amplitude: 0.06, omega: 0.5}",
              "smooth_step": "{kind: smooth_step}",
              "constant -0.03": "{kind: constant, value: -0.03}"}
SINE_LOAD = "{kind: sine, amplitude: 500.0, omega: 0.5}"


def high_freq_rms(t, u, tf, f_cut=10.0):
    """rms of u's content above f_cut (Hz) after tF (FFT of the tail, mean removed)."""
    sel = t >= tf
    x = u[sel] - np.mean(u[sel])
    if x.size < 16:
        return float("nan")
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(x.size, t[1] - t[0])
    X[f < f_cut] = 0.0
    return float(np.sqrt(np.mean(np.fft.irfft(X, x.size) ** 2)))


def peak_frequency(t, u, tf):
    """The strongest frequency (Hz) of u after tF above 1 Hz."""
    sel = t >= tf
    x = u[sel] - np.mean(u[sel])
    if x.size < 16:
        return float("nan")
    X = np.abs(np.fft.rfft(x))
    f = np.fft.rfftfreq(x.size, t[1] - t[0])
    X[f < 1.0] = 0.0
    return float(f[int(np.argmax(X))])


OVERLAYS: list = []


BASE = ["configs/sim.yaml"]


def run(sets, duration=10.0, overlays=None, base=None):
    files = [os.path.join(ROOT, f) for f in (BASE if base is None else base)]
    files += list(OVERLAYS if overlays is None else overlays)
    r = simulate(config.load(files, sets, typed=False), duration)
    t, s, u = r.col("t"), r.col("sigma_true"), r.col("u")
    tf = r.design["tf"]
    return {"t": t, "sigma": s, "u": u, "tf": tf, "sup": r.tracking["max_abs_sigma_after_tf"],
            "at_tf": r.tracking["sigma_at_tf"], "tv": r.control["total_variation_u"],
            "umax": r.control["max_abs_u"], "hf": high_freq_rms(t, u, tf), "diverged": r.diverged,
            "f_peak": peak_frequency(t, u, tf), "at_stop": bool(np.any(np.abs(r.col("y_true")) >= 0.072 - 1e-9))}


def _pool(jobs):
    with concurrent.futures.ProcessPoolExecutor(2) as pool:
        return list(pool.map(_job, jobs))


def _job(j):
    name, sets, overlays, base = j
    try:
        return name, run(sets, overlays=overlays, base=base)
    except Exception as exc:  # a design error is a row, not a crash
        return name, {"error": repr(exc)}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--config", action="append", default=[], help="overlay files merged over configs/sim.yaml")
    ap.add_argument("--base", action="append", default=[],
                    help="files in place of configs/sim.yaml (the unloaded twin: configs/twin.yaml, "
                         "configs/twin-tuned.yaml), overlays merged over them")
    ap.add_argument("--only", default="eight,loads,stalls,refs")
    a = ap.parse_args(argv)
    base = list(a.set)
    parts = a.only.split(",")
    jobs = []
    if "eight" in parts:
        for ref in REFS:
            for tf in (2.0, 3.0, 4.0, 5.0):
                jobs.append((f"eight {ref} tF={tf:g}", base + [f"controller.tf={tf}", f"reference={REFS[ref]}"]))
        jobs.append(("ism_sign sine tF=2", base + ["controller.kind=ism_sign"]))
    if "quick" in parts:
        jobs.append(("sine tF=2", base + ["controller.tf=2.0", f"reference={REFS['sine']}"]))
        jobs.append(("constant tF=4", base + ["controller.tf=4.0", f"reference={REFS['constant']}"]))
    if "loads" in parts:
        for name, d in (("+150 N step", "{kind: step, amplitude: 150.0, at: 4.0}"),
                        ("+300 N step", "{kind: step, amplitude: 300.0, at: 4.0}"),
                        ("200 N 2 Hz", "{kind: sine, amplitude: 200.0, omega: 12.566370614359172}")):
            jobs.append((f"load {name}", base + [f"disturbance=[{SINE_LOAD}, {d}]"]))
    if "stalls" in parts:
        st = "[{kind: stall, start: 3.0, duration: 0.005}, {kind: stall, start: 3.6, duration: 0.01}, " \
             "{kind: stall, start: 5.5, duration: 0.02}]"
        jobs.append(("stalls 5/10/20 ms", base + [f"sim.faults={st}"]))
    if "refs" in parts:
        for name, ref in OTHER_REFS.items():
            jobs.append((f"ref {name}", base + [f"reference={ref}"]))
    jobs = [(n, s, list(a.config), list(a.base) or BASE) for n, s in jobs]
    for name, r in _pool(jobs):
        if "error" in r:
            print(f"{name:26s} ERROR {r['error']}")
            continue
        extra = ""
        if name.startswith("load"):
            t, s = r["t"], r["sigma"]
            peak = np.max(np.abs(s[t >= 4.0]))
            late = np.max(np.abs(s[t >= 4.5]))
            extra = f" peak>=4s {peak * 1e3:6.3f} mm, from 4.5 s {late * 1e3:6.3f} mm"
        print(f"{name:26s} sup {r['sup'] * 1e3:7.3f} mm |s(tF)| {abs(r['at_tf']) * 1e3:6.3f} "
              f"TV {r['tv']:7.1f} V hf>10Hz {r['hf']:.3f} V @{r['f_peak']:.0f}Hz max|u| {r['umax']:.2f}"
              f"{' STOP' if r['at_stop'] else ''}{' DIVERGED' if r['diverged'] else ''}{extra}", flush=True)


if __name__ == "__main__":
    main()

"""``epneu-calibrate``'s command line: parse -> load -> :func:`~.experiment.run_calibration`
-> fit -> the fragment written, one line printed, the exit code.

The path checks, the locks and the exit codes are the session's (``epneu_rt.session``: the
ones ``epneu-run`` uses); what is this module's: the options (:func:`parse_args`), the wording
of an abort (the first fault, as ``aborted at t = … s: <kind>: <detail>``) and of an
inconclusive fit, and the ``--summary`` JSON.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import os
import sys
import time
from dataclasses import asdict

from .. import __version__
from .. import config as config_mod
from ..errors import ConfigError
from ..runtime.outputs import check_output, write_replacing
from ..session import EXIT_CONFIG, EXIT_ERROR, EXIT_FAULT, EXIT_OK, EXIT_RECORD, BenchUnavailable
from .fits import ChamberModel, Inconclusive, fit_friction, fit_staircase
from .output import render
from .staircase import Plan

log = logging.getLogger("epneu_rt.calibrate")


def parse_args(argv):
    from . import __doc__ as package_doc

    p = argparse.ArgumentParser(prog="epneu-calibrate", description=package_doc.splitlines()[0])
    p.add_argument("--config", action="append", metavar="FILE",
                   help="YAML configuration; repeatable (later files merge over earlier ones)")
    p.add_argument("--set", action="append", default=[], metavar="dotted.key=value",
                   help="override a configuration key (value parsed as YAML); repeatable")
    p.add_argument("--output", required=True, help="the calibration fragment to write (YAML)")
    p.add_argument("--fast", action="store_true", help="simulated time (sim backend)")
    d = Plan()
    p.add_argument("--amplitude", type=float, default=d.amplitude, help=f"largest |u|, V (default {d.amplitude})")
    p.add_argument("--levels", type=int, default=d.levels, help=f"levels per sign (default {d.levels})")
    p.add_argument("--hold", type=float, default=d.hold_s, help=f"s per level (default {d.hold_s})")
    p.add_argument("--band", type=float, default=d.band_m,
                   help=f"abort when the carriage is this far from its start, m (default {d.band_m})")
    p.add_argument("--max-speed", type=float, default=d.max_speed, help=f"abort above, m/s (default {d.max_speed})")
    p.add_argument("--friction", action="store_true",
                   help="also measure the static (breakaway) and Coulomb friction (about 8 s more; the load "
                        "must be off or constant)")
    p.add_argument("--summary", help="write the windows and the fit as JSON here")
    p.add_argument("--quiet", action="store_true", help="only warnings and the result line")
    p.add_argument("--version", action="version", version=f"epneu-rt {__version__}")
    return p.parse_args(argv)


def main(argv=None) -> int:
    from ..runtime.signals import run_entry_point   # the stop handlers first of all

    return run_entry_point(_main, argv)


def _say(text: str) -> None:
    print(f"epneu-calibrate: {text}", file=sys.stderr)


def _main(argv, stop) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    plan = Plan(amplitude=args.amplitude, levels=args.levels, hold_s=args.hold, band_m=args.band,
                max_speed=args.max_speed)
    sets = [*(["loop.mode=fast"] if args.fast else []), *args.set]
    if not any(s.split("=", 1)[0].strip() == "record.path" for s in args.set):
        # the calibration's log beside its result (cal.yaml -> cal.mcap), never over the last
        # experiment's runs/run.mcap; --set record.path=... names another
        sets.append(f"record.path={os.path.splitext(args.output)[0]}.mcap")
    try:
        cfg = config_mod.load(args.config, sets)
        plan.check(cfg)
        # before anything moves: regular files only (never a device node or a FIFO), writable, room
        out_path = check_output("--output", args.output)
        summary_path = check_output("--summary", args.summary) if args.summary else None
        if summary_path == out_path:
            raise ConfigError("--summary", f"{summary_path} is also --output")
        model = ChamberModel.from_config(cfg)
    except ConfigError as exc:
        _say(str(exc))
        return EXIT_CONFIG
    try:
        return _calibrate(cfg, plan, model, args, out_path, summary_path, stop)
    except ConfigError as exc:
        _say(str(exc))
        return EXIT_CONFIG
    except Exception as exc:  # noqa: BLE001 - one line to the operator, the traceback to the log
        log.exception("unexpected error")
        _say(f"internal error: {type(exc).__name__}: {exc}")
        return EXIT_ERROR


def fault_text(fault) -> str:
    """``<kind>: <detail>`` of a latched fault: the calibration's own limits and HAL errors say
    it in words (``error``), the supervisor's checks as ``key = value`` pairs."""
    _t, kind, detail = fault
    if set(detail) == {"error"}:
        return f"{kind}: {detail['error']}"
    return f"{kind}: " + ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}"
                                   for k, v in detail.items())


def _calibrate(cfg, plan, model, args, out_path, summary_path, stop) -> int:
    from ..record import RecordingError
    from ..runtime.locks import LockHeld
    from .experiment import run_calibration

    wall0 = time.perf_counter()
    try:
        session = run_calibration(cfg, plan, model, friction=args.friction, stop=stop,
                                  summary_path=summary_path, output_path=out_path)
    except LockHeld as exc:
        _say(str(exc))
        return EXIT_CONFIG
    except BenchUnavailable as exc:
        _say(str(exc))
        return EXIT_ERROR
    except RecordingError as exc:
        _say(f"cannot record the calibration: {exc}")
        return EXIT_RECORD
    run = session.result
    ctl = run.staircase
    if not run.completed:
        if run.fault is not None:
            t = run.fault[0]
            what = fault_text(run.fault)
        else:                                   # a stop signal (the loop's stop path)
            t = ctl.rec.t[-1] if ctl.rec.t else float("nan")
            what = f"stop: stop requested ({run.stop_reason})"
        _say(f"aborted at t = {t:.3f} s: {what}; outputs at the safe value, nothing written")
        return EXIT_FAULT
    ffit = None
    try:
        if ctl.inconclusive is not None:
            raise ctl.inconclusive
        if args.friction:
            fit, ws = session.staircase_fit
            log.info("valve: offset %+.2f mV, dead zone %.2f mV; friction fitted", fit.valve_offset * 1e3,
                     fit.valve_dead_zone * 1e3)
            ffit = fit_friction(ctl.rec_friction, model, ctl.friction["min_speed"])
        else:
            fit, ws = fit_staircase(ctl.rec_staircase, model, plan.settle_s)
    except Inconclusive as exc:
        _say(f"inconclusive: {exc}; outputs at the safe value, nothing written")
        return EXIT_FAULT
    wall = time.perf_counter() - wall0
    rec_s = ctl.rec_staircase
    info = {
        "version": __version__,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": " + ".join(args.config) if args.config else "(defaults)",
        "sets": list(args.set), "backend": cfg["hal"]["backend"], "mode": cfg["loop"]["mode"],
        "duration_s": rec_s.t[-1] - rec_s.t[0] if rec_s.t else 0.0, "amplitude": plan.amplitude,
        "max_excursion_m": ctl.max_excursion,
        "recentres": sum(1 for s in rec_s.spans if s.kind == "recentre"), "wall_s": wall,
    }
    if ctl.rec_friction is not None:
        info["friction_s"] = ctl.rec_friction.t[-1] - ctl.rec_friction.t[0]
        info["friction_min_speed"] = ctl.friction["min_speed"]
    try:
        write_replacing("--output", out_path, render(fit, ws, info, ffit))
        if summary_path:
            write_replacing("--summary", summary_path, json.dumps(
                {"info": info, "plan": asdict(plan), "fit": fit.as_dict(), "windows": [asdict(w) for w in ws],
                 "friction": None if ffit is None else ffit.as_dict()}, indent=1) + "\n")
    except OSError as exc:   # the disk filled during the experiment: one line, the bench is safe already
        _say(f"cannot write the result ({exc.strerror or exc}); the fit: valve_offset = "
             f"{fit.valve_offset * 1e3:+.2f} mV, valve_dead_zone = {fit.valve_dead_zone * 1e3:.2f} mV")
        return EXIT_ERROR
    print(f"epneu-calibrate: valve_offset = {fit.valve_offset * 1e3:+.2f} mV (+-{2e3 * fit.se_offset:.2f}), "
          f"valve_dead_zone = {fit.valve_dead_zone * 1e3:.2f} mV (+-{2e3 * fit.se_dead_zone:.2f}), "
          f"flow gain {fit.k_plus:.3f}/{fit.k_minus:.3f}, {len(ws)} windows over {info['duration_s']:.1f} s"
          + (f", static friction {ffit.static_friction:.1f} N, Coulomb {ffit.coulomb_friction:.1f} N"
             if ffit is not None else "") + f" -> {out_path}", flush=True)
    if run.log_incomplete():
        r = run.record
        _say(f"the log {r.get('path')} is incomplete ({(r.get('failure') or {}).get('reason') or r.get('error') or ''}"
             f"{r.get('dropped', 0)} rows dropped, {r.get('lost', 0)} lost); the calibration is written")
        return EXIT_RECORD
    return EXIT_OK

"""``epneu-run``: parse -> load config -> build -> arm -> run -> summary.

Exit codes: 0 run completed (duration reached or SIGINT/SIGTERM), 2 bad
configuration or refused arming (one line on stderr naming the key/problem),
1 the bench could not be opened or an unexpected error, 3 a fault latched
during the run (outputs went to the safe state; see the summary's ``faults``),
4 the log is incomplete: the recording failed (disk full, writer died or stuck; see
``record.on_error``) or rows were dropped (the summary's ``record``: ``rows`` = ``written`` +
``dropped`` + ``lost``). A bench fault (3) takes precedence over 4.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import warnings

from . import __version__, _build
from . import config as config_mod
from .errors import ArmingError, ConfigError, DesignError, MissingExtra, require_extra
from .record import RecordingError, jsonable
from .runtime.locks import InstanceLock, LockHeld, bench_lock_path, output_lock_path
from .runtime.outputs import SUMMARY_MIN_FREE, check_output

log = logging.getLogger("epneu_rt")

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_FAULT, EXIT_RECORD = 0, 1, 2, 3, 4


def parse_args(argv):
    p = argparse.ArgumentParser(prog="epneu-run", description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", metavar="FILE",
                   help="YAML configuration (default: the embedded sim default); repeatable: later "
                        "files merge over earlier ones (e.g. --config bench.yaml --config cal.yaml)")
    p.add_argument("--duration", type=float, help="run length in s (loop.duration); 0 = until signalled")
    p.add_argument("--fast", action="store_true", help="simulated time, as fast as possible (sim backend)")
    p.add_argument("--output", help="MCAP file to record to (record.path)")
    p.add_argument("--summary", help="write the run's summary as JSON to this file")
    p.add_argument("--set", action="append", default=[], metavar="dotted.key=value",
                   help="override a configuration key (value parsed as YAML); repeatable")
    p.add_argument("--no-record", action="store_true", help="do not record (record.enabled: false)")
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    p.add_argument("--serve", action="store_true",
                   help="stay up as a bench service: safe idle loop, experiments on request (epneu-ctl)")
    p.add_argument("--quiet", action="store_true", help="only warnings and the summary")
    p.add_argument("--version", action="version", version=f"epneu-rt {__version__}")
    return p.parse_args(argv)


def load_config(args) -> dict:
    sets = []
    if args.duration is not None:
        sets.append(f"loop.duration={args.duration!r}")
    if args.fast:
        sets.append("loop.mode=fast")
    if args.output is not None:
        if not args.output or args.output.endswith(os.sep):
            raise ConfigError("--output", f"must name a file, got {args.output!r}")
        sets.append(f"record.path={json.dumps(args.output)}")
    if args.no_record:
        sets.append("record.enabled=false")
    return config_mod.load(args.config, [*sets, *args.set])


def main(argv=None) -> int:
    from .runtime.signals import run_entry_point   # the stop handlers first of all

    return run_entry_point(_main, argv)


def _main(argv, stop) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        cfg = load_config(args)
    except ConfigError as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.print_config:
        print(config_mod.dump(cfg), end="")
        return EXIT_OK
    if args.serve:   # the daemon as a bench service (epneu_rt/serve.py): its own exit codes, same meaning
        from .serve import serve_main

        return serve_main(cfg, args, stop, sys.modules[__name__])
    try:
        return run(cfg, args.summary, stop=stop)
    except (ConfigError, ArmingError, LockHeld) as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except RecordingError as exc:   # the writer could not start: nothing moved (outputs safe)
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_RECORD
    except Exception as exc:  # never die silently: traceback to the log, one line to the operator
        log.exception("unexpected error")
        print(f"epneu-run: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR


def check_paths(cfg: dict, summary_path: str | None) -> None:
    """Before anything moves: the log and the summary can be written where they are asked to
    be (ConfigError naming ``record.path`` or ``--summary``)."""
    targets = [("--summary", summary_path)] if summary_path else []
    if cfg["record"]["enabled"]:
        targets.insert(0, ("record.path", cfg["record"]["path"]))
    for key, path in targets:   # one check with epneu-calibrate's (runtime/outputs.py)
        check_output(key, path, 2 * cfg["record"]["chunk_size"] if key == "record.path" else SUMMARY_MIN_FREE)
    if cfg["live"]["enabled"] is True:   # asked for explicitly: its extra must be there (auto: a warning)
        try:
            require_extra("live", "live.enabled: true", "foxglove")
        except MissingExtra:
            raise ConfigError("live.enabled", "true needs the [live] extra (foxglove-sdk is not installed): "
                                              "pip install 'epneu-rt[live]'") from None


def acquire_locks(cfg: dict) -> list:
    """One bench, one daemon: lock the output file and the CAN bench (LockHeld names the PID)."""
    locks = []
    try:
        if cfg["record"]["enabled"]:
            locks.append(InstanceLock(output_lock_path(cfg["record"]["path"]),
                                      f"the output {cfg['record']['path']}").acquire())
        if cfg["hal"]["backend"] == "socketcan":
            c = cfg["can"]
            locks.append(InstanceLock(bench_lock_path(c["interface"], c["channel"]),
                                      f"the bench on {c['interface']} {c['channel']}").acquire())
    except BaseException:
        for lock in locks:
            lock.release()
        raise
    return locks


def run(cfg: dict, summary_path: str | None = None, stop=None) -> int:
    """Build everything from a validated configuration, run, report. Returns the exit code.

    ``stop``: the process's :class:`~epneu_rt.runtime.signals.StopRequest` (``main`` installs
    it first thing); a stop signal during set-up or arming ends the run at the next stage
    boundary through the same stop path (outputs safe, log closed, summary written)."""
    from .runtime.signals import StopRequest

    stop = StopRequest() if stop is None else stop
    check_paths(cfg, summary_path)
    locks = acquire_locks(cfg)
    try:
        return _run(cfg, summary_path, stop)
    finally:
        for lock in locks:
            lock.release()


def _run(cfg: dict, summary_path: str | None, stop) -> int:
    from hal import HalError

    from . import arming
    from .assemble import build_backend, build_controller
    from .runtime.loop import Runtime
    from .runtime.sdnotify import Notifier

    backend = build_backend(cfg)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            controller = build_controller(cfg)
        except DesignError as exc:
            raise ConfigError("controller", str(exc)) from None
    for w in caught:
        log.warning("%s", w.message)

    runtime = Runtime(cfg, backend, controller)
    stop.attach(runtime)
    design = pred = recorder = None
    notifier = Notifier(unset_environment=True)  # before the recorder: its process must not inherit it
    runtime.notifier = notifier
    wall0 = time.perf_counter()
    try:
        try:
            design = runtime.arm()
        except HalError as exc:
            print(f"epneu-run: cannot open the bench ({cfg['hal']['backend']}): {exc}", file=sys.stderr)
            return EXIT_ERROR
        except DesignError as exc:
            raise ConfigError("controller", str(exc)) from None
        if not stop.requested:
            pred = arming.check_feasible(cfg, arming.initial_plant(cfg, design["x0"],
                                                                   0.5 * (runtime.m0.p_P + runtime.m0.p_N)))
            log.info("%s", _build.summary())
            log.info("armed: tF=%.3g s x0=%s delta0=%s predicted over %.3g s: max|u|=%.3g V", design["tf"],
                     [round(v, 6) for v in design["x0"]], [round(v, 4) for v in design["delta0"]],
                     pred["horizon_s"], pred["max_abs_u"])
        if not stop.requested:
            if cfg["loop"]["mode"] != "fast" and cfg["loop"]["cpu"] is not None:
                try:  # pin before the recorder starts: its writer moves to the CPUs the loop does not use
                    os.sched_setaffinity(0, {cfg["loop"]["cpu"]})
                except (OSError, AttributeError):
                    pass  # RealtimeSetup.apply() warns
            if cfg["record"]["enabled"]:
                recorder = _start_recorder(cfg, design, pred)
                runtime.rec = recorder
        if not stop.requested:
            notifier.ready(status=f"armed, tF={design['tf']:g} s")
            bar = _progress_bar(cfg, runtime)
            wall0 = time.perf_counter()
            try:
                runtime.run()
            finally:
                if bar is not None:
                    bar.close()
        else:
            log.info("stop requested (%s) before the loop started: stopping safely", stop.reason)
    finally:
        wall = time.perf_counter() - wall0
        notifier.stopping()
        backend.close()
        rec_stats = recorder.close() if recorder is not None else {"path": None, "messages": 0}

    summary = build_summary(cfg, runtime, design, pred, wall, rec_stats, backend.stats())
    print_summary(summary)
    if summary_path:
        with open(summary_path, "w", encoding="utf-8") as fh:
            json.dump(jsonable(summary), fh, indent=2)
            fh.write("\n")
    return exit_code(summary)


def exit_code(summary: dict) -> int:
    """3 for a bench or control fault; else 4 when the log is incomplete; else 0."""
    if any(f["kind"] != "record_failed" for f in summary["faults"]):
        return EXIT_FAULT
    r = summary["record"]
    if r.get("failure") or r.get("error") or r.get("dropped") or r.get("lost"):
        return EXIT_RECORD
    return EXIT_FAULT if summary["faults"] else EXIT_OK


PROGRESS_MIN_S = 30.0   # simulated seconds: shorter fast runs end before a bar is worth it


def _progress_bar(cfg, runtime):
    """A progress bar for long fast runs on a terminal (nothing when stdout is not one): the
    loop calls it every ``progress_every`` cycles, a few microseconds per thousand cycles."""
    lc = cfg["loop"]
    if lc["mode"] != "fast" or not lc["duration"] >= PROGRESS_MIN_S or not (sys.stdout.isatty() and sys.stderr.isatty()):
        return None
    from tqdm import tqdm

    n = int(round(lc["duration"] * lc["rate_hz"]))
    bar = tqdm(total=n, unit="cycle", unit_scale=True, file=sys.stderr, desc="epneu-run --fast", leave=False)

    def update(k):
        bar.update(k + 1 - bar.n)   # tqdm limits its own redraws (mininterval)

    runtime.progress = update
    return bar


def _start_recorder(cfg, design, pred, live="config"):
    """The run's recorder, started. ``live``: the writer's live-view options, by default from
    the configuration (``--serve`` passes its bridge's ``{"forward": path}`` or None)."""
    from .record import Recorder

    r = cfg["record"]
    path = r["path"]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    queue = r["queue_size"]
    meta = {
        "config": config_mod.as_dict(cfg),
        "config_yaml": {"yaml": config_mod.dump(cfg)},
        "design": design,
        "arming": pred,
        "run": {"version": __version__, "backend": cfg["hal"]["backend"], "mode": cfg["loop"]["mode"],
                "build": "compiled" if _build.compiled() else "pure"},
    }
    rec = Recorder(path, metadata=meta, queue_size=queue, chunk_size=r["chunk_size"],
                   rotate_mb=r["rotate_mb"], rotate_s=r["rotate_s"],
                   # simulated time outruns any writer: wait for it rather than drop
                   block_when_full=cfg["loop"]["mode"] == "fast",
                   writer_priority=_writer_priority(cfg),
                   live=_live_options(cfg) if live == "config" else live, status_line=_status_line(cfg))
    rec.start()
    if rec.live_url:
        log.info("live view: %s (Foxglove: Open connection, Foxglove WebSocket; docs/live.md)", rec.live_url)
    return rec


def live_enabled(cfg) -> bool:
    """``live.enabled``: ``auto`` = on in realtime runs (that record), off in fast mode."""
    on = cfg["live"]["enabled"]
    if on == "auto":
        return cfg["loop"]["mode"] == "realtime" and bool(cfg["record"]["enabled"])
    return on is True


def _live_options(cfg):
    """What the writer process needs to serve the live view, or None (docs/live.md)."""
    if not live_enabled(cfg):
        return None
    return {"bind": cfg["live"]["bind"], "port": cfg["live"]["port"]}


def _status_line(cfg) -> bool:
    """Realtime runs on a terminal: the writer prints a one-line status every few seconds."""
    return cfg["loop"]["mode"] == "realtime" and sys.stdout.isatty() and sys.stderr.isatty()


def _writer_priority(cfg) -> int:
    """FIFO priority for the MCAP writer: realtime runs only, always below the loop's."""
    lc = cfg["loop"]
    if lc["mode"] != "realtime" or lc["priority"] <= 1:
        return 0
    return min(cfg["record"]["writer_priority"], lc["priority"] - 1)


def build_summary(cfg, runtime, design, pred, wall, rec_stats, backend_stats) -> dict:
    timing = runtime.timing()
    sim_time = runtime.cycles * runtime.period
    timing["wall_s"] = wall
    timing["loop_wall_s"] = loop_wall = runtime.loop_wall_s   # the cycles only (no gc.collect, set-up)
    timing["loop_time_s"] = sim_time
    timing["realtime_factor"] = sim_time / loop_wall if loop_wall > 0 else None
    return {
        "design": None if design is None else {
            "tf": design["tf"], "x0": design["x0"], "M": design["M"], "delta0": design["delta0"],
            "kind": design["kind"], "tracking_K": design["tracking_K"]},
        "arming": pred,
        "tracking": runtime.stats.tracking(),
        "control": runtime.stats.control(),
        "timing": timing,
        "faults": runtime.fault_list(),
        "record": _record_summary(runtime, rec_stats),
        "backend": backend_stats,
        "stop_reason": runtime.stop_reason,
        "build": _build.status(),
    }


def _record_summary(runtime, rec_stats) -> dict:
    """The recorder's counts, plus where the loop saw its failure (loop time, policy)."""
    rec = dict(rec_stats)
    rec["stop_rows"] = runtime.stop_rows
    if runtime.record_failure is not None:
        rec["failure"] = {**(rec.get("failure") or {}), **runtime.record_failure}
    elif rec.get("failure"):
        rec["failure"] = {**rec["failure"], "t": None, "policy": "found when closing the log"}
    return rec


def print_summary(s: dict) -> None:
    from .runtime.metrics import fmt

    tr, c, t = s["tracking"], s["control"], s["timing"]
    lines = [
        f"epneu-run: {t['cycles']} cycles ({t['loop_time_s']:.3f} s loop time) in {t['wall_s']:.3f} s wall, "
        f"mode {t['mode']}, realtime factor {fmt(t['realtime_factor'])}, stop: {s['stop_reason']}",
        ("  design: none (stopped before arming completed)" if s["design"] is None else
         f"  design: {s['design']['kind']} tF = {s['design']['tf']:g} s, delta0 = "
         + "[" + ", ".join(f"{v:.4f}" for v in s["design"]["delta0"]) + "]"),
        f"  tracking: |sigma(tF/2)| = {fmt(tr['sigma_at_half_tf'], 1e3)} mm, |sigma(tF)| = "
        f"{fmt(tr['sigma_at_tf'], 1e3)} mm, sup after tF = {fmt(tr['max_abs_sigma_after_tf'], 1e3)} mm, "
        f"rms after tF = {fmt(tr['rms_sigma_after_tf'], 1e3)} mm",
        f"  control: max |u| = {fmt(c['max_abs_u'])} V, total variation = {fmt(c['total_variation_u'])} V, "
        f"saturated {fmt(c['saturated_fraction'], 100)} %",
        f"  build: {'compiled (Cython)' if s['build']['compiled'] else 'pure Python: ' + str(s['build']['reason'])}",
        f"  timing: compute p50/p99/max = {fmt(t['compute_us']['p50'])}/{fmt(t['compute_us']['p99'])}/"
        f"{fmt(t['compute_us']['max'])} us, wake-up p50/p99/max = {fmt(t['wakeup_latency_us']['p50'])}/"
        f"{fmt(t['wakeup_latency_us']['p99'])}/{fmt(t['wakeup_latency_us']['max'])} us, overruns {t['overruns']}, "
        f"first cycle {fmt(t.get('start_delay_s'))} s after arming",
        f"  record: {s['record'].get('path')} ({s['record'].get('messages', 0)} cycle messages"
        + (f" of {s['record']['rows']} rows" if s["record"].get("rows") else "")
        + (f", {s['record']['dropped']} dropped" if s["record"].get("dropped") else "")
        + (f", {s['record']['lost']} lost" if s["record"].get("lost") else "") + ")",
    ]
    fail = s["record"].get("failure")
    if fail:
        lines.append(f"  RECORDING FAILED (log incomplete) at t = {fmt(fail.get('t'))} s: {fail.get('reason')} "
                     f"[record.on_error: {fail.get('policy')}]")
    if s["faults"]:
        f0 = s["faults"][0]
        lines.append(f"  FAULT: {len(s['faults'])} latched, first at t = {f0['t']:.4f} s: {f0['kind']} {f0['detail']}")
    else:
        lines.append("  faults: none")
    print("\n".join(lines), flush=True)


if __name__ == "__main__":
    sys.exit(main())

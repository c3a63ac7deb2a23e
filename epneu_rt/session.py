"""One experiment session, below every entry point: configuration -> backend and controller ->
arming -> recorder -> run -> :class:`Summary`.

``epneu-run`` (``cli``: parse -> load -> :func:`run_experiment` -> print, exit code),
``epneu-sweep``'s task (the :class:`Summary` object, in process), ``epneu-run --serve`` (its
experiments' paths, recorder and summary), ``epneu-calibrate`` (paths, bench lock, exit codes)
and the research scripts compose these parts. Nothing here parses a command line, prints or
exits: a failure is an exception (:class:`BenchUnavailable`, ``ConfigError``, ``ArmingError``,
``LockHeld``, ``RecordingError``) and the entry point words it.

Exit codes (the meaning every entry point shares): 0 the run completed (duration reached or
stopped by a signal), 1 the bench could not be opened or an unexpected error, 2 bad
configuration or refused arming, 3 a fault latched during the run (outputs went to the safe
state), 4 the log is incomplete (the recording failed or rows were dropped). A bench fault (3)
takes precedence over 4.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import time
import warnings
from dataclasses import dataclass, field

from . import __version__, _build
from . import config as config_mod
from .errors import ConfigError, DesignError, MissingExtra, require_extra
from .record import jsonable
from .runtime.locks import InstanceLock, bench_lock_path, output_lock_path
from .runtime.outputs import SUMMARY_MIN_FREE, check_output

log = logging.getLogger("epneu_rt")   # the daemon's log name, as before the session had a module

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_FAULT, EXIT_RECORD = 0, 1, 2, 3, 4


class BenchUnavailable(Exception):
    """The bench could not be opened (exit 1): nothing moved. The text names the backend."""


# --- configuration ------------------------------------------------------------------------------
def command_line_sets(*, duration: float | None = None, fast: bool = False, output: str | None = None,
                      no_record: bool = False) -> list[str]:
    """The ``--set`` items that ``epneu-run``'s own options stand for (``--duration``, ``--fast``,
    ``--output``, ``--no-record``), in that order, before the user's ``--set`` items."""
    sets = []
    if duration is not None:
        sets.append(f"loop.duration={duration!r}")
    if fast:
        sets.append("loop.mode=fast")
    if output is not None:
        if not output or output.endswith(os.sep):
            raise ConfigError("--output", f"must name a file, got {output!r}")
        sets.append(f"record.path={json.dumps(output)}")
    if no_record:
        sets.append("record.enabled=false")
    return sets


@dataclass(frozen=True)
class ConfigSource:
    """Where a configuration comes from: YAML files merged in order (None: the embedded sim
    default) and ``--set`` overrides. ``load(*more)`` adds overrides after these (serve's
    experiments: their own keys and log path)."""
    files: tuple | None
    sets: tuple = ()

    def load(self, *more_sets: str) -> dict:
        return config_mod.load(None if self.files is None else list(self.files), [*self.sets, *more_sets])


# --- paths and locks ----------------------------------------------------------------------------
def check_paths(cfg: dict, summary_path: str | None) -> None:
    """Before anything moves: the log and the summary can be written where they are asked to
    be, with room for them (ConfigError naming ``record.path`` or ``--summary``)."""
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


def bench_lock(cfg: dict) -> InstanceLock | None:
    """The CAN bench's instance lock (not yet acquired), or None for a simulated bench."""
    if cfg["hal"]["backend"] != "socketcan":
        return None
    c = cfg["can"]
    return InstanceLock(bench_lock_path(c["interface"], c["channel"]), f"the bench on {c['interface']} {c['channel']}")


def acquire_locks(cfg: dict) -> list:
    """One bench, one daemon: lock the output file and the CAN bench (LockHeld names the PID)."""
    locks = []
    try:
        if cfg["record"]["enabled"]:
            locks.append(InstanceLock(output_lock_path(cfg["record"]["path"]),
                                      f"the output {cfg['record']['path']}").acquire())
        bench = bench_lock(cfg)
        if bench is not None:
            locks.append(bench.acquire())
    except BaseException:
        for lock in locks:
            lock.release()
        raise
    return locks


@contextlib.contextmanager
def held_locks(cfg: dict):
    """:func:`acquire_locks` for the ``with`` block."""
    locks = acquire_locks(cfg)
    try:
        yield locks
    finally:
        for lock in locks:
            lock.release()


# --- the recorder -------------------------------------------------------------------------------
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


def start_recorder(cfg, design, pred, live="config"):
    """The run's recorder, started. ``live``: the writer's live-view options, by default from
    the configuration (``--serve`` passes its bridge's ``{"forward": path}`` or None)."""
    from .record import Recorder

    r = cfg["record"]
    path = r["path"]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    meta = {
        "config": config_mod.as_dict(cfg),
        "config_yaml": {"yaml": config_mod.dump(cfg)},
        "design": design,
        "arming": pred,
        "run": {"version": __version__, "backend": cfg["hal"]["backend"], "mode": cfg["loop"]["mode"],
                "build": "compiled" if _build.compiled() else "pure"},
    }
    rec = Recorder(path, metadata=meta, queue_size=r["queue_size"], chunk_size=r["chunk_size"],
                   rotate_mb=r["rotate_mb"], rotate_s=r["rotate_s"],
                   # simulated time outruns any writer: wait for it rather than drop
                   block_when_full=cfg["loop"]["mode"] == "fast",
                   writer_priority=_writer_priority(cfg),
                   live=_live_options(cfg) if live == "config" else live, status_line=_status_line(cfg))
    rec.start()
    if rec.live_url:
        log.info("live view: %s (Foxglove: Open connection, Foxglove WebSocket; docs/live.md)", rec.live_url)
    return rec


# --- the summary --------------------------------------------------------------------------------
@dataclass
class Summary:
    """What one run did: the JSON of ``epneu-run --summary`` (:meth:`to_json`), field for field
    in that order. ``serve``: a serving daemon's experiment adds its own section."""
    design: dict | None
    arming: dict | None
    tracking: dict
    control: dict
    timing: dict
    faults: list
    record: dict
    backend: dict
    stop_reason: str | None
    build: dict
    serve: dict | None = field(default=None)
    #: the perturbation actuator (load.enabled): rms/max of F_ext - F_ext,ref, N
    load: dict | None = field(default=None)

    def to_json(self) -> dict:
        """The summary as JSON data (NaN -> null, tuples -> lists): equal to the file read back."""
        d = {k: getattr(self, k) for k in ("design", "arming", "tracking", "control", "timing", "faults",
                                             "record", "backend", "stop_reason", "build")}
        if self.serve is not None:
            d["serve"] = self.serve
        if self.load is not None:
            d["load"] = self.load
        return jsonable(d)

    def write(self, path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.to_json(), fh, indent=2)
            fh.write("\n")

    def log_incomplete(self) -> bool:
        """The log lost rows: the recording failed, or rows were dropped or lost."""
        r = self.record
        return bool(r.get("failure") or r.get("error") or r.get("dropped") or r.get("lost"))

    def exit_code(self) -> int:
        """3 for a bench or control fault; else 4 when the log is incomplete; else 0."""
        if any(f["kind"] != "record_failed" for f in self.faults):
            return EXIT_FAULT
        if self.log_incomplete():
            return EXIT_RECORD
        return EXIT_FAULT if self.faults else EXIT_OK

    def problem(self) -> str | None:
        """One line for a run that did not end well (the first fault, or why the log is
        incomplete); None for a clean run."""
        if self.faults:
            f0 = self.faults[0]
            return (f"{len(self.faults)} fault(s), first at t = {f0.get('t', float('nan')):.4f} s: "
                    f"{f0.get('kind')} {f0.get('detail', '')}").rstrip()
        r = self.record
        fail = r.get("failure") or {}
        if fail or r.get("error"):
            return f"the log is incomplete: {fail.get('reason') or r.get('error')}"
        if r.get("dropped") or r.get("lost"):
            return f"the log is incomplete: {r.get('dropped', 0)} rows dropped, {r.get('lost', 0)} lost"
        return None


def build_summary(cfg, runtime, design, pred, wall, rec_stats, backend_stats) -> Summary:
    timing = runtime.timing()
    sim_time = runtime.cycles * runtime.period
    timing["wall_s"] = wall
    timing["loop_wall_s"] = loop_wall = runtime.loop_wall_s   # the cycles only (no gc.collect, set-up)
    timing["loop_time_s"] = sim_time
    timing["realtime_factor"] = sim_time / loop_wall if loop_wall > 0 else None
    return Summary(
        design=None if design is None else {
            "tf": design["tf"], "x0": design["x0"], "M": design["M"], "delta0": design["delta0"],
            "kind": design["kind"], "tracking_K": design["tracking_K"]},
        arming=pred,
        tracking=runtime.stats.tracking(),
        control=runtime.stats.control(),
        timing=timing,
        faults=runtime.fault_list(),
        record=_record_summary(runtime, rec_stats),
        backend=backend_stats,
        stop_reason=runtime.stop_reason,
        build=_build.status(),
        load=runtime.stats.load() if runtime.load_on else None,
    )


def _record_summary(runtime, rec_stats) -> dict:
    """The recorder's counts, plus where the loop saw its failure (loop time, policy)."""
    rec = dict(rec_stats)
    rec["stop_rows"] = runtime.stop_rows
    if runtime.record_failure is not None:
        rec["failure"] = {**(rec.get("failure") or {}), **runtime.record_failure}
    elif rec.get("failure"):
        rec["failure"] = {**rec["failure"], "t": None, "policy": "found when closing the log"}
    return rec


def summary_text(s: Summary) -> str:
    """The summary as the lines ``epneu-run`` prints."""
    from .runtime.metrics import fmt

    tr, c, t, rec = s.tracking, s.control, s.timing, s.record
    lines = [
        f"epneu-run: {t['cycles']} cycles ({t['loop_time_s']:.3f} s loop time) in {t['wall_s']:.3f} s wall, "
        f"mode {t['mode']}, realtime factor {fmt(t['realtime_factor'])}, stop: {s.stop_reason}",
        ("  design: none (stopped before arming completed)" if s.design is None else
         f"  design: {s.design['kind']} tF = {s.design['tf']:g} s, delta0 = "
         + "[" + ", ".join(f"{v:.4f}" for v in s.design["delta0"]) + "]"),
        f"  tracking: |sigma(tF/2)| = {fmt(tr['sigma_at_half_tf'], 1e3)} mm, |sigma(tF)| = "
        f"{fmt(tr['sigma_at_tf'], 1e3)} mm, sup after tF = {fmt(tr['max_abs_sigma_after_tf'], 1e3)} mm, "
        f"rms after tF = {fmt(tr['rms_sigma_after_tf'], 1e3)} mm",
        f"  control: max |u| = {fmt(c['max_abs_u'])} V, total variation = {fmt(c['total_variation_u'])} V, "
        f"saturated {fmt(c['saturated_fraction'], 100)} %",
        f"  build: {'compiled (Cython)' if s.build['compiled'] else 'pure Python: ' + str(s.build['reason'])}",
        f"  timing: compute p50/p99/max = {fmt(t['compute_us']['p50'])}/{fmt(t['compute_us']['p99'])}/"
        f"{fmt(t['compute_us']['max'])} us, wake-up p50/p99/max = {fmt(t['wakeup_latency_us']['p50'])}/"
        f"{fmt(t['wakeup_latency_us']['p99'])}/{fmt(t['wakeup_latency_us']['max'])} us, overruns {t['overruns']}, "
        f"first cycle {fmt(t.get('start_delay_s'))} s after arming",
        f"  record: {rec.get('path')} ({rec.get('messages', 0)} cycle messages"
        + (f" of {rec['rows']} rows" if rec.get("rows") else "")
        + (f", {rec['dropped']} dropped" if rec.get("dropped") else "")
        + (f", {rec['lost']} lost" if rec.get("lost") else "") + ")",
    ]
    if s.load is not None:
        ld = s.load
        lines.insert(4, f"  load: rms(F_ext - F_ext,ref) = {fmt(ld['rms_error'])} N, max |F_ext - F_ext,ref| = "
                        f"{fmt(ld['max_abs_error'])} N, max |F_ext,ref| = {fmt(ld['max_abs_ref'])} N "
                        f"({ld['cycles']} cycles measured)")
    fail = rec.get("failure")
    if fail:
        lines.append(f"  RECORDING FAILED (log incomplete) at t = {fmt(fail.get('t'))} s: {fail.get('reason')} "
                     f"[record.on_error: {fail.get('policy')}]")
    if s.faults:
        f0 = s.faults[0]
        lines.append(f"  FAULT: {len(s.faults)} latched, first at t = {f0['t']:.4f} s: {f0['kind']} {f0['detail']}")
    else:
        lines.append("  faults: none")
    return "\n".join(lines)


def print_summary(s: Summary) -> None:
    print(summary_text(s), flush=True)


# --- one experiment, stage by stage -------------------------------------------------------------
class Session:
    """One experiment on one bench: :meth:`build` (backend, controller, Runtime), :meth:`arm`
    (design on the bench's first sample, the arming prediction), :meth:`start_recorder`,
    :meth:`run` (the loop), :meth:`close` (bench and log closed) -> :class:`Summary`.

    ``stop``: the process's :class:`~epneu_rt.runtime.signals.StopRequest` (an entry point
    installs it first thing; the default one is not installed, so nothing process-wide
    changes); a stop during set-up or arming ends the run at the next stage boundary through
    the same stop path (outputs safe, log closed, a summary)."""

    def __init__(self, cfg: dict, stop=None):
        from .runtime.signals import StopRequest

        self.cfg = cfg
        self.stop = StopRequest() if stop is None else stop
        self.backend = self.controller = self.runtime = self.notifier = None
        self.design = self.prediction = self.recorder = None
        self.wall_s = 0.0
        self._wall0 = time.perf_counter()

    def build(self) -> None:
        """configuration -> backend (not yet open) and controller -> the Runtime."""
        from .assemble import build_backend, build_controller
        from .runtime.loop import Runtime
        from .runtime.sdnotify import Notifier

        self.backend = build_backend(self.cfg)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                self.controller = build_controller(self.cfg)
            except DesignError as exc:
                raise ConfigError("controller", str(exc)) from None
        for w in caught:
            log.warning("%s", w.message)
        self.runtime = Runtime(self.cfg, self.backend, self.controller)
        self.stop.attach(self.runtime)
        # before the recorder: its process must not inherit systemd's socket
        self.notifier = self.runtime.notifier = Notifier(unset_environment=True)
        self._wall0 = time.perf_counter()   # a run stopped before its loop: wall time from here

    def arm(self) -> None:
        """Open the bench, design on its first sample (BenchUnavailable: it would not open),
        then predict the run and refuse what the bench cannot follow (ArmingError)."""
        from hal import HalError

        from . import arming

        cfg, runtime = self.cfg, self.runtime
        try:
            self.design = design = runtime.arm()
        except HalError as exc:
            raise BenchUnavailable(f"cannot open the bench ({cfg['hal']['backend']}): {exc}") from None
        except DesignError as exc:
            raise ConfigError("controller", str(exc)) from None
        if self.stop.requested:
            return
        m0 = runtime.m0
        self.prediction = pred = arming.check_feasible(cfg, arming.initial_plant(cfg, design["x0"],
                                                                                 0.5 * (m0.p_P + m0.p_N)))
        log.info("%s", _build.summary())
        log.info("armed: tF=%.3g s x0=%s delta0=%s predicted over %.3g s: max|u|=%.3g V", design["tf"],
                 [round(v, 6) for v in design["x0"]], [round(v, 4) for v in design["delta0"]],
                 pred["horizon_s"], pred["max_abs_u"])

    def start_recorder(self) -> None:
        """Pin the loop's CPU (so the writer starts on the others), then start the log
        (``record.enabled``)."""
        cfg = self.cfg
        if cfg["loop"]["mode"] != "fast" and cfg["loop"]["cpu"] is not None:
            try:
                os.sched_setaffinity(0, {cfg["loop"]["cpu"]})
            except (OSError, AttributeError):
                pass  # RealtimeSetup.apply() warns
        if cfg["record"]["enabled"]:
            self.recorder = self.runtime.rec = start_recorder(cfg, self.design, self.prediction)

    def run(self, progress=None) -> None:
        """The loop, to its end. ``progress``: ``(cfg, runtime) -> bar or None``, made right
        before the loop (a bar's ``close()`` is called after it)."""
        self.notifier.ready(status=f"armed, tF={self.design['tf']:g} s")
        bar = progress(self.cfg, self.runtime) if progress is not None else None
        self._wall0 = time.perf_counter()
        try:
            self.runtime.run()
        finally:
            if bar is not None:
                bar.close()

    def close(self) -> dict:
        """Stop feeding systemd, close the bench and the log; -> the recorder's counts."""
        self.wall_s = time.perf_counter() - self._wall0
        if self.notifier is not None:
            self.notifier.stopping()
        if self.backend is not None:
            self.backend.close()
        return self.recorder.close() if self.recorder is not None else {"path": None, "messages": 0}

    def summary(self, rec_stats: dict) -> Summary:
        return build_summary(self.cfg, self.runtime, self.design, self.prediction, self.wall_s, rec_stats,
                             self.backend.stats())

    def outcome(self, rec_stats: dict):
        """What :meth:`execute` returns once the session closed: the :class:`Summary` here; a
        subclass its own (the calibration's run)."""
        return self.summary(rec_stats)

    def execute(self, progress=None):
        """build -> arm -> recorder -> run -> close -> :meth:`outcome` (a Summary), each stage
        skipped once a stop is requested (the run then ends safely before the loop)."""
        self.build()
        try:
            self.arm()
            if not self.stop.requested:
                self.start_recorder()
            if not self.stop.requested:
                self.run(progress)
            else:
                log.info("stop requested (%s) before the loop started: stopping safely", self.stop.reason)
        finally:
            rec_stats = self.close()
        return self.outcome(rec_stats)


def run_experiment(cfg: dict, *, stop=None, summary_path: str | None = None, progress=None) -> Summary:
    """One run from a validated configuration: paths checked (the log's, and ``summary_path``'s
    if the caller will write one), the output and the bench locked, then :meth:`Session.execute`.
    Raises ConfigError, ArmingError, LockHeld (exit 2), RecordingError (the writer could not
    start: exit 4), BenchUnavailable (exit 1)."""
    check_paths(cfg, summary_path)
    with held_locks(cfg):
        return Session(cfg, stop).execute(progress)

"""``epneu-run --config FILE --serve``: the daemon as a bench service.

The daemon opens the bench once, drives the safe value, sends READY=1 and keeps the one 1 kHz
loop (:class:`epneu_rt.runtime.loop.Runtime`) running for its whole life, as a sequence of
*segments* on the same open backend:

* an **idle** segment: ``serve.idle: hold`` (the default) a low-gain position hold where
  the segment found the piston (:mod:`epneu_rt.control.hold`: a valve's null offset would
  otherwise creep it into a stop), ``safe_value`` 0 V on both valves (u = 0); on a fault the
  safe value, 0 V (serve mode refuses a ``safety.safe_voltage`` other than 0, where that would
  not be the safe state); the supervisor checking every sample (pressures, stroke, position
  jumps, stale or frozen sensors, non-finite values, speed, the hold's error) and the systemd
  watchdog fed from its cycles; nothing is recorded; ``status`` reports its last sample and
  command;
* an **experiment** segment: the configured controller (with the request's overrides), its
  own recorder (one MCAP per experiment, ``<record.path stem>-<UTC start>-e<NNN>.mcap``) and
  its own summary beside it (``.summary.json``).

States: (``starting`` until the first idle cycle) ``idle -> arming -> running -> stopping -> idle``; any fault -> ``faulted`` (outputs
safe, the idle loop goes on) until an explicit ``reset``. A fault in an experiment stops it
(log closed, summary written) and the daemon idles faulted.

Requests come through :meth:`Server.handle` (``handle(request: dict) -> dict``: one JSON
object in, one out), which any thread may call: the control socket's event loop and its two
small pools of threads (:class:`ControlSocket`, a unix stream socket, ``serve.socket``, mode
0660; the loop's clock sleeps without the GIL so that they run, and they take SCHED_FIFO 1
where the loop has FIFO so that a thread holding the GIL is not preempted by ordinary
processes). An experiment may only lower the daemon's ``limits.*`` and may not loosen its
``record.on_error``; none arms within ``safety.stroke_margin`` of the stroke limit. The live view's
Foxglove services are clients of that socket (:class:`LiveBridge`, :mod:`epneu_rt.record.bridge`:
one process for the daemon's life that also publishes the state on /epneu/status and each
experiment's cycles, which its writer forwards). ``handle`` never
touches the bench: it changes the state under a lock and asks the loop to end its segment
(``Runtime.request_stop``); the main thread, which owns the loop, starts the next one. The
work of a ``start`` runs in the calling thread (overrides validated by the same schema as
``--set``, the controller built and designed on the latest idle sample) and in a worker
process (the arming prediction, seconds of compiled simulation that would hold the GIL),
while the idle loop keeps the bench safe. Refusals are replies (``ok: false`` and a
``reason``) and never change the state.

Transitions between segments keep the deadline grid: the next segment's first deadline is the
next free slot of the same grid on CLOCK_MONOTONIC, so the gap is a whole number of missed
cycles, counted (``status``'s ``transitions``, each experiment summary's ``serve``); the
outputs hold the safe value through it (the segment that ends drives it; an experiment
starts from the idle loop's 0 V). The backend sees one continuous time across segments.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import multiprocessing
import os
import queue
import select
import selectors
import socket
import stat
import subprocess
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from datetime import datetime, timezone

from . import arming, session
from . import config as config_mod
from .assemble import build_backend, build_controller
from .control.controller import _Base
from .control.hold import HoldController, flow_gain_ratio
from .control.model import controller_model_section
from .errors import ArmingError, ConfigError, DesignError
from .record import jsonable
from .runtime.clocks import TimerClock, TriggerClock
from .runtime.locks import InstanceLock, LockHeld, output_lock_path
from .runtime.loop import Runtime

log = logging.getLogger("epneu_rt.serve")

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_FAULT, EXIT_INCOMPLETE = 0, 1, 2, 3, 4
REQUESTS = ("status", "start", "stop", "reset", "shutdown")
#: keys an experiment may not override: they were fixed when the daemon opened the bench
#: (``loop.duration`` is the exception: an experiment's length)
DAEMON_KEYS = ("hal", "can", "sim", "serve", "safety", "loop", "record.path")
#: between the design the prediction checked and the one the experiment starts from (the
#: latest idle sample), the piston may have moved at most this much (m); else the prediction
#: runs again from there, up to ARMING_ATTEMPTS times
MAX_ARMING_MOVE = 2.0e-3
ARMING_ATTEMPTS = 3
MAX_REQUEST_BYTES = 65536
RESET_SETTLE_CYCLES = 50       # a reset reports the state after this many fresh idle cycles


def _release_removing(lock) -> None:
    """An experiment's output lock: its file removed while still held, then released (one
    ``.NAME.lock`` per experiment would otherwise stay beside each log)."""
    try:
        os.unlink(lock.path)
    except OSError:
        pass
    lock.release()


class Refused(Exception):
    """A request refused: the reason goes back in the reply; the state does not change."""


class IdleController(_Base):
    """The idle segment's "controller" with ``serve.idle: safe_value``: u = 0 every cycle (both servo-distributors at 0 V,
    their neutral; with a ``safety.safe_voltage`` other than 0 a fault's safe state differs
    from idle's). It keeps the latest sample for the next experiment's design (``m_last``)."""

    kind = "idle"

    def __init__(self, cfg):   # no design: nothing of _Base.__init__ is needed
        self.period = 1.0 / cfg["loop"]["rate_hz"]
        self.tf = float(cfg["controller"]["tf"])
        self.u_max = float(cfg["limits"]["u_max"])
        self._reset_signals()
        self.m_last = None

    def step(self, t, m):
        self.m_last = m
        self.y_hat = m.position
        return 0.0


def idle_controller(cfg):
    """The idle segment's controller (``serve.idle``): the position hold, its gains set for
    the flow per volt the controller's model knows, or 0 V."""
    if cfg["serve"]["idle"] != "hold":
        return IdleController(cfg)
    model = controller_model_section(cfg["plant"], cfg["controller"]["model"])
    return HoldController(cfg, flow_gain_ratio(model["psi_plus"], config_mod.PSI_PLUS))


class ShiftedBackend:
    """The daemon's open backend as each segment's Runtime sees it: a segment's loop time
    starts at 0, the backend sees the daemon's own continuous time (``offset`` + t)."""

    def __init__(self, backend):
        self.b = backend
        self.offset = 0.0

    def read(self, now):
        return self.b.read(now + self.offset)

    def write(self, u_P, u_N, now, load_force=0.0):
        self.b.write(u_P, u_N, now + self.offset, load_force)

    def after_cycle(self, now):
        self.b.after_cycle(now + self.offset)

    def safe_state(self):
        self.b.safe_state()

    def wait_for_sample(self, timeout):
        return self.b.wait_for_sample(timeout)

    def sync(self, timeout):
        return self.b.sync(timeout)

    def stats(self):
        return self.b.stats()


class GridClock(TimerClock):
    """The timer clock of a segment: its first deadline is the next free slot of the
    daemon's deadline grid (:meth:`Server._segment_starts`), not ``now + 2 periods``."""

    def __init__(self, period, n_max, busy_wait, server, segment):
        TimerClock.__init__(self, period, n_max, busy_wait)
        self.server = server
        self.segment = segment
        self.release_gil = True    # the control socket's threads run while the loop sleeps

    def start(self):
        self.k = 0
        self.streak = 0
        self.t_start = self.server._segment_starts(self.segment, self.period)


class ServeTriggerClock(TriggerClock):
    """One cycle per sensor frame (``loop.trigger: sensor_frame``); a segment's start is
    registered the same way (its gap is measured on the wall clock)."""

    def __init__(self, backend, period, timeout, n_max, server, segment):
        TriggerClock.__init__(self, backend, period, timeout, n_max)
        self.server = server
        self.segment = segment

    def start(self):
        self.k = 0
        self.server._segment_starts(self.segment, self.period)


class Segment:
    """One stretch of the loop: the idle loop or an experiment."""

    def __init__(self, kind, runtime, exp=None):
        self.kind, self.rt, self.exp = kind, runtime, exp
        self.n0 = 0                 # its first cycle's index on the daemon's grid
        self.missed_before = 0      # cycles missed in the transition into it
        self.started = threading.Event()
        self.clock = None
        self.counted = False        # its cycles are in Server.cycles


class Experiment:
    def __init__(self, n, stamp, cfg, sets, duration, mcap, summary):
        self.n, self.stamp, self.cfg, self.sets, self.duration = n, stamp, cfg, sets, duration
        self.id = f"e{n:03d}"
        self.mcap, self.summary_path = mcap, summary
        self.rt = None
        self.recorder = None
        self.lock = None
        self.pred = None
        self.segment = None
        self.done = threading.Event()
        self.segment_started = threading.Event()
        self.idle_after = None
        self.predicted_x0 = None    # x(0) of the design the arming prediction checked
        self.result = None          # the reply's summary of how it ended
        self.wall0 = 0.0


def _die_with(parent_pid: int) -> None:
    """The prediction worker's initializer: end when the daemon is gone, however it ended
    (SIGKILL included). PR_SET_PDEATHSIG would follow the thread that spawned the worker, which
    may be a request's; a thread that watches the parent's PID follows the process. The
    multiprocessing resource tracker ends by itself once no process holds its pipe."""
    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        os._exit(0)

    threading.Thread(target=watch, name="die-with-the-daemon", daemon=True).start()


def _prediction_pool() -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_die_with, initargs=(os.getpid(),))


def _warm():
    """Run in the prediction worker once at start-up: import what the prediction needs."""
    from . import arming as _a  # noqa: F401
    return os.getpid()


def _predict(data, base_dir, initial):
    """The arming prediction (worker process): ('ok', prediction) or ('refused', reason).
    ``data``: the configuration as plain data (the typed one holds classes made at run time,
    which do not pickle), validated again here."""
    try:
        cfg = config_mod.validate(data, base_dir=base_dir)
        return "ok", arming.check_feasible(cfg, initial)
    except ArmingError as exc:
        return "refused", str(exc)
    except DesignError as exc:
        return "refused", f"cannot arm: {exc}"


class Server:
    """The bench service (module docstring). ``source``: where each experiment's configuration
    comes from (the daemon's files and overrides, :class:`epneu_rt.session.ConfigSource`); its
    paths, recorder and summary are the session's, as a plain ``epneu-run``'s."""

    def __init__(self, cfg, source, stop):
        self.cfg, self.source, self.stop = cfg, source, stop
        self.period = 1.0 / cfg["loop"]["rate_hz"]
        self._lock = threading.RLock()
        self._state = "starting"    # until the idle loop's first cycle
        self._shutdown = None       # the reason, once asked
        self._reset = False
        self._next_exp = None       # an armed experiment waiting for the loop
        self._exp = None            # the experiment running (or stopping)
        self._last = None           # how the last experiment ended
        self._carry = None          # a fault carried into the next idle segment
        self._n = 0
        self.current = None         # the Segment the loop runs
        self._grid0 = None          # CLOCK_MONOTONIC of the grid's cycle 0
        self._last_n = -1           # the grid index of the last cycle that ran
        self._t_end = 0.0           # when it ran (monotonic s)
        self.transitions = []       # (from, to, missed cycles)
        self._prev_kind = None
        self.cycles = 0             # every segment's cycles
        self._finishers = []
        self.backend = None
        self.shift = None
        self.notifier = None
        self.pool = None
        self.rt_setup = None
        self.live = None            # the live view's bridge process (LiveBridge), when serving
        # between experiments the load is not commanded (0 N): its reference starts with each
        # experiment's t = 0 (issue 27)
        idle_cfg = config_mod.replace(cfg, {"safety": {"on_fault": "stay"}, "load": {"enabled": False}})
        self.idle_cfg = idle_cfg

    # --- requests ---------------------------------------------------------------------
    def handle(self, request: dict) -> dict:
        """One request (a dict: ``{"request": "status" | "start" | "stop" | "reset" |
        "shutdown", ...}``), one reply (a dict with ``ok``, ``state`` and, when refused, a
        ``reason``). Thread-safe; blocks while a ``start`` arms or a ``stop`` closes the log."""
        try:
            if not isinstance(request, dict):
                raise Refused("a request is a JSON object, e.g. {\"request\": \"status\"}")
            kind = request.get("request")
            if kind not in REQUESTS:
                raise Refused(f"unknown request {kind!r}; known: {', '.join(REQUESTS)}")
            return getattr(self, "_req_" + kind)(request)
        except Refused as exc:
            return {"ok": False, "state": self.state(), "reason": str(exc)}
        except (RecursionError, OverflowError, MemoryError) as exc:
            # a hostile value (nested too deeply, a number too large for a float): one line each way
            log.warning("request refused: %s: %s", type(exc).__name__, str(exc)[:200])
            return {"ok": False, "state": self.state(),
                    "reason": f"a value in the request is out of range ({type(exc).__name__}: {str(exc)[:200]})"}
        except Exception as exc:   # a bug answers, it does not take the daemon down
            log.exception("request %r failed", request)
            return {"ok": False, "state": self.state(), "reason": f"internal error: {type(exc).__name__}: {exc}"}

    def state(self) -> str:
        with self._lock:
            seg = self.current
            if self._state == "idle" and seg is not None and seg.kind == "idle" and seg.rt.sup.faulted:
                return "faulted"
            return self._state

    def _fault(self):
        seg = self.current
        if seg is None or not seg.rt.sup.faulted:
            return None
        t, kind, detail = seg.rt.sup.fault
        return {"t": t, "kind": kind, "detail": jsonable(detail)}

    def _req_status(self, request) -> dict:
        with self._lock:
            seg, exp = self.current, self._exp
            out = {"ok": True, "state": self.state(), "pid": os.getpid(), "cycles": self.cycles + (
                seg.rt.cycles if seg is not None and not seg.counted else 0), "fault": self._fault(),
                "transitions": self._transitions(), "last": self._last, "experiment": None,
                "time_s": self._daemon_time(seg), "live": self._live_status(),
                "segment": None if seg is None or seg.clock is None else {
                    "kind": seg.kind, "cycles": seg.rt.cycles, "overruns": seg.clock.overruns}}
            out["bench"] = self._bench_status(seg)
            if exp is not None:
                rt = exp.rt
                out["experiment"] = {"id": exp.id, "mcap": exp.mcap, "summary": exp.summary_path,
                                     "t": rt.cycles * rt.period, "duration": exp.cfg["loop"]["duration"],
                                     "overrides": exp.sets, "faults": len(rt.sup.faults),
                                     "record_failure": jsonable(rt.record_failure)}
            return out

    def _bench_status(self, seg):
        """The last sample (position m, pressures Pa) and the command written after it (V:
        u and the valves' u_P, u_N; the safe value while faulted), or None before the first."""
        if seg is None:
            return None
        rt = seg.rt
        m = rt._last_m
        if m is None:
            return None
        if rt.sup.faulted:
            u, u_P = 0.0, rt.safe_v
            u_N = u_P
        else:
            u = rt.ctl.u
            u_P, u_N = u, -u
        return {"t": m.t, "position": m.position, "p_P": m.p_P, "p_N": m.p_N, "u": u, "u_P": u_P, "u_N": u_N,
                "idle": self.cfg["serve"]["idle"] if seg.kind == "idle" else None,
                "hold_position": getattr(rt.ctl, "y_hold", None)}

    def _live_status(self):
        b = self.live
        if b is None or not b.alive():
            return None
        return {"url": b.url, "services": b.services}

    def _live_forward(self):
        """An experiment writer's live-view options: forward to the bridge, or none."""
        b = self.live
        return {"forward": b.forward} if b is not None and b.alive() else None

    def _daemon_time(self, seg):
        """The daemon's time (s) on its deadline grid: what the backend sees."""
        if seg is None or seg.clock is None or self.shift is None:
            return 0.0
        return self.shift.offset + seg.clock.k * self.period

    def _transitions(self) -> dict:
        missed = [m for _, _, m in self.transitions]
        return {"count": len(missed), "max_missed_cycles": max(missed) if missed else None,
                "last_missed_cycles": missed[-1] if missed else None,
                "recent": [list(t) for t in self.transitions[-10:]]}

    def _req_start(self, request) -> dict:
        sets = request.get("set", [])
        if sets is None:
            sets = []
        if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
            raise Refused("set: a list of \"dotted.key=value\" strings")
        for s in sets:
            key, eq, _ = s.partition("=")
            key = key.strip()
            if not eq or not key:
                raise Refused(f"set: {s!r} is not dotted.key=value")
            if key != "loop.duration" and any(key == d or key.startswith(d + ".") for d in DAEMON_KEYS):
                raise Refused(f"{key}: fixed for the daemon's life (restart the service with a new configuration)")
        duration = request.get("duration")
        if duration is not None:
            try:
                ok = not isinstance(duration, bool) and isinstance(duration, (int, float)) and (
                    math.isfinite(duration) and duration >= 0)
            except OverflowError:   # an int of 400 digits
                ok = False
            if not ok:
                shown = repr(duration) if not isinstance(duration, int) or abs(duration) < 10 ** 30 else \
                    f"an integer of {len(str(abs(duration)))} digits"
                raise Refused(f"duration: a number of seconds >= 0 (0 = until stopped), got {shown}")
        with self._lock:
            st = self.state()
            if self._shutdown:
                raise Refused("the daemon is shutting down")
            if st == "faulted":
                f = self._fault()
                raise Refused(f"faulted ({f['kind']} at t = {f['t']:.3f} s): reset first")
            if st != "idle":
                raise Refused(f"cannot start: the daemon is {st}"
                              + (f" (experiment {self._exp.id})" if self._exp is not None else ""))
            self._state = "arming"
            n = self._n + 1    # taken only by an experiment that starts (one arms at a time)
        exp = None
        try:
            exp = self._arm(n, sets, duration)
            with self._lock:
                seg = self.current
                if self._shutdown:
                    raise Refused("the daemon is shutting down")
                if seg is None or seg.kind != "idle" or seg.rt.sup.faulted:
                    raise Refused("a fault latched while arming: " + json.dumps(self._fault()))
                self._next_exp = exp
                self._n = n
                seg.rt.request_stop("start")
        except BaseException:
            with self._lock:
                if self._state == "arming":
                    self._state = "idle"
            if exp is not None:
                self._discard(exp)
            raise
        exp.segment_started.wait(30.0)
        if exp.segment is None:
            exp.done.wait(30.0)
            return {"ok": False, "state": self.state(), "reason": "the daemon shut down before the experiment started",
                    **(exp.result or {})}
        d = exp.rt.design
        self.notifier.status(f"running experiment {exp.id}")
        log.info("experiment %s started: %s (overrides %s)", exp.id, exp.mcap, exp.sets)
        return {"ok": True, "state": self.state(), "experiment": exp.id, "mcap": exp.mcap,
                "summary": exp.summary_path, "duration": exp.cfg["loop"]["duration"],
                "design": {"tf": d["tf"], "x0": d["x0"]}, "arming": exp.pred,
                "transition_missed_cycles": exp.segment.missed_before if exp.segment else None}

    def _arm(self, n, sets, duration) -> Experiment:
        """Validate, design, predict, open the log: everything before anything moves. The
        idle loop keeps the bench safe meanwhile."""
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        base = self.cfg["record"]["path"]
        root, ext = os.path.splitext(base)
        mcap = f"{root}-{stamp}-e{n:03d}{ext or '.mcap'}"
        summary = f"{root}-{stamp}-e{n:03d}.summary.json"
        exp_sets = list(sets) + ([f"loop.duration={duration!r}"] if duration is not None else [])
        try:
            cfg = self.source.load(*exp_sets, f"record.path={json.dumps(mcap)}")
            session.check_paths(cfg, summary)
        except ConfigError as exc:
            raise Refused(str(exc)) from None
        self._check_daemon_bounds(cfg)
        for path in (mcap, summary):
            if os.path.exists(path):
                raise Refused(f"{path} exists already")
        exp = Experiment(n, stamp, cfg, list(sets), duration, mcap if cfg["record"]["enabled"] else None, summary)
        try:
            ctl = build_controller(cfg)
        except DesignError as exc:
            raise Refused(f"config error: controller: {exc}") from None
        # design on the latest idle sample, predict from it (worker process), design again on the
        # then latest sample: the experiment starts from that one. If the piston moved more than
        # MAX_ARMING_MOVE meanwhile (a load on it while idle), predict again from there.
        m = self._latest_sample()
        self._check_start_position(cfg, m)
        try:
            design0 = ctl.arm(0.0, m)
        except DesignError as exc:
            raise Refused(f"config error: controller: {exc}") from None
        for attempt in range(ARMING_ATTEMPTS):
            pred = self._predict(cfg, arming.initial_plant(cfg, design0["x0"], 0.5 * (m.p_P + m.p_N)))
            m = self._latest_sample()
            design = ctl.arm(0.0, m)   # the design the experiment starts from: the latest idle sample
            t_design = time.monotonic()   # the first cycle's delay counts from here (recorder start included)
            moved = abs(design["x0"][0] - design0["x0"][0])
            if moved <= MAX_ARMING_MOVE:
                break
            design0 = design
        else:
            raise Refused(f"the piston keeps moving while arming ({moved * 1e3:.1f} mm during the last "
                          f"prediction, limit {MAX_ARMING_MOVE * 1e3:g} mm): start again")
        exp.pred = pred
        log.info("experiment e%03d armed: tF=%.3g s x0=%s predicted over %.3g s: max|u|=%.3g V", n, design["tf"],
                 [round(v, 6) for v in design["x0"]], pred["horizon_s"], pred["max_abs_u"])
        try:
            if cfg["record"]["enabled"]:
                exp.lock = InstanceLock(output_lock_path(mcap), f"the output {mcap}").acquire()
                exp.recorder = session.start_recorder(cfg, design, pred, live=self._live_forward())
        except LockHeld as exc:
            self._discard(exp)
            raise Refused(str(exc)) from None
        except Exception as exc:
            self._discard(exp)
            raise Refused(f"cannot record to {mcap}: {type(exc).__name__}: {exc}") from None
        # the recorder's start takes a while (a process, seconds under emulation): the design the
        # experiment starts from is made after it, on the latest idle sample, within
        # MAX_ARMING_MOVE of the predicted one (the log's metadata holds the predicted design)
        m = self._latest_sample()
        try:
            self._check_start_position(cfg, m)
        except Refused:
            self._discard(exp)
            raise
        predicted = design
        design = ctl.arm(0.0, m)
        t_design = time.monotonic()
        moved = abs(design["x0"][0] - predicted["x0"][0])
        if moved > MAX_ARMING_MOVE:
            self._discard(exp)
            raise Refused(f"the piston moved {moved * 1e3:.1f} mm while the log opened (limit "
                          f"{MAX_ARMING_MOVE * 1e3:g} mm): start again")
        exp.predicted_x0 = predicted["x0"]
        rt = Runtime(cfg, self.shift, ctl, exp.recorder, self.notifier)
        rt.design, rt.m0 = design, m
        rt._armed_at = t_design
        rt.exit_on_fault = True        # a fault ends the experiment; the daemon idles faulted
        rt.rt = self.rt_setup
        exp.rt = rt
        exp.idle_after = self._new_idle()
        return exp

    def _check_daemon_bounds(self, cfg) -> None:
        """The daemon's own ``limits.*`` and ``record.on_error`` bound every experiment: a limit
        may only be lowered, and ``record.on_error: continue`` (a run that goes on without its
        log) only where the daemon's own configuration says ``continue``."""
        own = self.cfg
        for key, value in config_mod.as_dict(cfg)["limits"].items():
            cap = own["limits"][key]
            if isinstance(value, (int, float)) and value > cap:
                raise Refused(f"limits.{key}: an experiment may only lower the daemon's limits "
                              f"({value:g} asked, the daemon's configuration has {cap:g})")
        if cfg["record"]["on_error"] != own["record"]["on_error"] and own["record"]["on_error"] == "safe":
            raise Refused("record.on_error: the daemon's configuration has safe (a failed recording stops the "
                          "experiment); an experiment cannot loosen it to continue")

    @staticmethod
    def _check_start_position(cfg, m) -> None:
        """No experiment arms within ``safety.stroke_margin`` of the supervisor's stroke limit
        (itself ``stroke_margin`` from the stop): the first cycles would fault, or the motion
        start against the stop."""
        s = cfg["safety"]
        room = s["stroke_limit"] - 2.0 * s["stroke_margin"]
        if not abs(m.position) <= room:
            raise Refused(f"the piston is at {m.position * 1e3:.1f} mm, within safety.stroke_margin "
                          f"({s['stroke_margin'] * 1e3:g} mm) of the stroke limit "
                          f"({(s['stroke_limit'] - s['stroke_margin']) * 1e3:g} mm): move it towards the "
                          f"centre (|y| <= {room * 1e3:g} mm) first")

    def _predict(self, cfg, initial) -> dict:
        """The arming prediction in the worker process (the idle loop goes on meanwhile)."""
        try:
            verdict, pred = self.pool.submit(_predict, config_mod.as_dict(cfg), cfg.get("_base_dir"),
                                             initial).result(timeout=300)
        except BrokenProcessPool:   # the worker died (killed?): a new one for the next start
            self.pool = _prediction_pool()
            raise Refused("the arming prediction's worker process died; start again") from None
        if verdict != "ok":
            raise Refused(pred)
        return pred

    def _latest_sample(self):
        seg = self.current
        m = seg.rt.ctl.m_last if seg is not None and seg.kind == "idle" else None
        if m is None:
            raise Refused("no sample from the bench yet")
        return m

    def _discard(self, exp):
        """An experiment armed but never run: close and remove what it opened."""
        if exp.recorder is not None:
            try:
                exp.recorder.close()
            except Exception:
                log.exception("closing the recorder of %s", exp.id)
            exp.recorder = None
            for p in (exp.mcap,):
                try:
                    os.unlink(p)
                except OSError:
                    pass
        if exp.lock is not None:
            _release_removing(exp.lock)
            exp.lock = None

    def _req_stop(self, request) -> dict:
        with self._lock:
            st, exp = self.state(), self._exp
            if st != "running" or exp is None:
                raise Refused(f"nothing to stop: the daemon is {st}")
            exp.rt.request_stop("stop")
        exp.done.wait(60.0)
        return {"ok": True, "state": self.state(), **(exp.result or {"experiment": exp.id})}

    def _req_reset(self, request) -> dict:
        with self._lock:
            st = self.state()
            if st != "faulted":
                raise Refused(f"nothing to reset: the daemon is {st}")
            self._reset = True
            old = self.current
            old.rt.request_stop("reset")
        # the reply tells whether the fault is gone: the new idle segment's first cycles
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            seg = self.current
            if seg is not old and seg is not None and (seg.rt.cycles >= RESET_SETTLE_CYCLES or seg.rt.sup.faulted):
                break
            time.sleep(0.01)
        st = self.state()
        if st == "faulted":
            return {"ok": False, "state": st, "fault": self._fault(),
                    "reason": "the fault is still there after reset: " + json.dumps(self._fault())}
        return {"ok": True, "state": st}

    def _req_shutdown(self, request) -> dict:
        self.request_stop("shutdown")
        return {"ok": True, "state": self.state(), "shutdown": True}

    def request_stop(self, reason="signal"):
        """A stop signal or ``shutdown``: end the running experiment safely, then the daemon."""
        with self._lock:
            if self._shutdown is None:
                self._shutdown = reason
            seg = self.current
        if seg is not None:
            seg.rt.request_stop(reason)

    # --- the loop (main thread) ---------------------------------------------------------
    def _segment_starts(self, seg, period) -> float:
        """A segment's clock starts: its first deadline on the grid, the backend's time
        offset, the transition's missed cycles. Returns the first deadline (monotonic s)."""
        now = time.monotonic()
        if self._grid0 is None:
            self._grid0 = now + 2.0 * period
            n = 0
        elif isinstance(seg.clock, TriggerClock):
            # one cycle per sensor frame: no deadline grid; the gap is the wall time since the
            # last cycle in periods, and the daemon's time goes on by that much
            n = self._last_n + 1 + max(0, int((now - self._t_end) / period))
        else:
            n = max(self._last_n + 1, int(math.ceil((now + 0.5 * period - self._grid0) / period)))
        seg.n0 = n
        seg.missed_before = max(0, n - self._last_n - 1) if self._last_n >= 0 else 0
        if self._prev_kind is not None:
            self.transitions.append((self._prev_kind, seg.kind, seg.missed_before))
        self._prev_kind = seg.kind
        self.shift.offset = n * period
        if seg.kind == "idle":
            seg.rt._armed_at = now     # built ahead: its "design" is its start
        if self._state == "starting":
            self._state = "idle"
        seg.started.set()
        if seg.exp is not None:
            seg.exp.segment_started.set()
        return self._grid0 + n * period

    def _new_idle(self, carry=None) -> Segment:
        """An idle segment, built ahead where it can be (the transition stays short). Its
        controller: the position hold (``serve.idle: hold``) or 0 V (``safe_value``)."""
        ctl = idle_controller(self.idle_cfg)
        rt = Runtime(self.idle_cfg, self.shift, ctl, None, self.notifier)
        rt.exit_on_fault = False
        rt._armed_at = time.monotonic()
        rt.rt = self.rt_setup
        seg = Segment("idle", rt)
        if carry is not None:
            self._carry_into(seg, carry)
        return seg

    @staticmethod
    def _carry_into(seg, carry):
        """A fault of the last experiment: the idle loop after it starts faulted (until reset),
        with the fault's own time (the experiment's loop time; ``detail`` names the experiment)."""
        t, kind, detail = carry
        seg.rt.sup.latch(t, kind, **detail)

    def _run_segment(self, seg) -> None:
        rt = seg.rt
        lc = rt.cfg["loop"]
        n_max = int(round(rt.duration / rt.period)) if (seg.kind == "experiment" and rt.duration > 0) else None
        if lc["trigger"] == "sensor_frame":
            clock = ServeTriggerClock(self.shift, rt.period, rt.trigger_timeout, n_max, self, seg)
        else:
            clock = GridClock(rt.period, n_max, rt.busy_wait, self, seg)
        rt.clock = seg.clock = clock
        t0 = time.perf_counter()
        try:
            rt._loop(clock)
        finally:
            rt.loop_wall_s = time.perf_counter() - t0
            rt.overruns = clock.overruns
            rt.max_overrun_streak = clock.max_streak
            rt._safe()
            clock.segment = None   # no reference cycle (segment -> runtime -> clock -> segment): with
            # the collector off in serve mode, a cycle would keep each segment (two 20 000-bin
            # histograms, ~320 kB) for ever, one per reset (issue 25 item 5)
            self._last_n = seg.n0 + clock.k - 1
            self._t_end = time.monotonic()
            if rt.stop_reason is None:
                rt.stop_reason = "duration"

    def loop(self) -> None:
        """The main thread: segment after segment until shutdown. The next segment is built
        before the current one ends (an experiment by its ``start``, the idle loop after an
        experiment by that ``start`` too), so a transition does little more than swap them."""
        import queue

        finish_q = queue.SimpleQueue()
        finisher = threading.Thread(target=self._finisher, args=(finish_q,), name="finish", daemon=True)
        finisher.start()
        self._finishers.append(finisher)
        prev = None
        after = None                 # the idle segment built for after the last experiment
        exp = None
        try:
            while True:
                with self._lock:
                    exp, self._next_exp = self._next_exp, None
                    if self._shutdown:
                        if exp is not None:
                            self._state = "stopping"
                            self._exp = exp
                        break
                    if exp is not None:
                        seg = exp.segment = Segment("experiment", exp.rt, exp)
                        self._state = "running"
                        self._exp = exp
                    else:
                        if self._reset:
                            self._carry, self._reset = None, False
                            after = None
                        if after is not None:
                            seg, after = after, None
                        else:
                            seg = self._new_idle(self._carry)
                    self.current = seg
                if exp is not None:
                    exp.wall0 = time.perf_counter()
                self._run_segment(seg)
                if exp is not None:
                    after = exp.idle_after
                    f = seg.rt.sup.fault
                    with self._lock:
                        self._state = "stopping"
                        if f is not None:
                            self._carry = (f[0], f[1], dict(f[2], experiment=exp.id))
                            self._carry_into(after, self._carry)
                with self._lock:
                    self.cycles += seg.rt.cycles
                    seg.counted = True
                if prev is not None:
                    del self.transitions[:-1000]
                    log.info("transition %s -> %s: %d cycles missed", prev.kind, seg.kind, seg.missed_before)
                prev = seg
                if exp is not None:
                    if self._shutdown:
                        self._finish(exp)
                    else:
                        finish_q.put(exp)   # closed and summarised while the idle loop runs
                    exp = None
            if exp is not None:   # armed, never run: the shutdown came first
                exp.wall0 = time.perf_counter()
                exp.rt.stop_reason = self._shutdown
                self._finish(exp)
        finally:
            finish_q.put(None)

    def _finisher(self, q):
        while True:
            exp = q.get()
            if exp is None:
                return
            try:
                self._finish(exp)
            except Exception:
                log.exception("finishing experiment %s", exp.id)
                exp.done.set()

    def _finish(self, exp) -> None:
        """An experiment's loop ended (outputs safe): close its log, write its summary."""
        rt = exp.rt
        wall = time.perf_counter() - exp.wall0
        try:
            rec_stats = exp.recorder.close() if exp.recorder is not None else {"path": None, "messages": 0}
        except Exception as exc:
            log.exception("closing the log of %s", exp.id)
            rec_stats = {"path": exp.mcap, "messages": 0, "error": f"{type(exc).__name__}: {exc}"}
        if exp.lock is not None:
            _release_removing(exp.lock)
        exp.segment_started.set()
        seg, after = exp.segment, exp.idle_after
        if seg is not None and after is not None and not self._shutdown:
            after.started.wait(5.0)    # the idle loop after it: its transition's missed cycles
        summary = session.build_summary(exp.cfg, rt, rt.design, exp.pred, wall, rec_stats, self.backend.stats())
        summary.serve = {"experiment": exp.id, "overrides": exp.sets, "duration": exp.cfg["loop"]["duration"],
                         "predicted_x0": exp.predicted_x0,
                         "transition_in_missed_cycles": seg.missed_before if seg is not None else None,
                         "transition_out_missed_cycles": (after.missed_before if seg is not None and after is not None
                                                          and after.started.is_set() else None)}
        try:
            session.print_summary(summary)
        except OSError:
            pass
        error = None
        try:
            summary.write(exp.summary_path)
        except OSError as exc:
            error = f"cannot write the summary {exp.summary_path}: {exc.strerror or exc}"
            log.error("%s", error)
        faults = summary.faults
        code = summary.exit_code()   # as epneu-run's: 3 a fault, 4 the log incomplete, 0
        if error is not None and code == EXIT_OK:
            code = EXIT_INCOMPLETE
        exp.result = {"experiment": exp.id, "mcap": exp.mcap, "summary": exp.summary_path,
                      "stop_reason": rt.stop_reason, "cycles": rt.cycles, "faults": len(faults),
                      "fault": faults[0] if faults else None, "record": jsonable(summary.record),
                      "log_complete": not summary.log_incomplete(),
                      "exit_code": code, "summary_error": error}
        log.info("experiment %s ended (%s): %d cycles, %d faults", exp.id, rt.stop_reason, rt.cycles, len(faults))
        with self._lock:
            self._last = exp.result
            if self._exp is exp:
                self._exp = None
            if self._state == "stopping":
                self._state = "idle"
        self.notifier.status("faulted" if self.state() == "faulted" else "idle")
        exp.done.set()
        gc.collect()


class _Conn:
    """One client connection of the control socket: its request bytes, then its reply."""

    __slots__ = ("sock", "fd", "inbuf", "out", "deadline", "since", "dispatched")

    def __init__(self, sock, now):
        self.sock, self.inbuf, self.out = sock, b"", None
        self.fd = sock.fileno()     # the key in ControlSocket._conns (a closed socket's fileno is -1)
        self.since = now
        self.deadline = now + ControlSocket.REQUEST_DEADLINE_S
        self.dispatched = False


class ControlSocket:
    """The control socket: a unix stream socket, one JSON request per connection (a line),
    one JSON reply (a line).

    One thread runs an event loop (``selectors``) over every connection: it accepts, reads
    each request against a deadline (``REQUEST_DEADLINE_S``; a client that sends nothing is
    closed), answers ``status`` itself at once, and hands the requests that wait (``start``
    arms for seconds, ``stop`` closes the log, ``reset`` waits for fresh idle cycles) to
    small fixed pools of threads: ``stop`` and ``shutdown`` have their own, so a flood of
    other requests never delays them. At most ``MAX_CONNECTIONS`` are open at once: beyond,
    the oldest that has not yet sent its request is closed; a pool whose queue is full
    answers ``busy`` (the client retries briefly). Replies are written by the event loop,
    against ``REPLY_DEADLINE_S``. Threads: 1 + ``WORKERS`` + ``STOP_WORKERS``, whatever comes."""

    MAX_CONNECTIONS = 256
    #: the event loop's share of one CPU (and of the GIL) at most: after a round of work it
    #: sleeps, GIL released, for (1 / DUTY - 1) times that round's CPU time
    DUTY = 0.25
    REQUEST_DEADLINE_S = 2.0
    REPLY_DEADLINE_S = 5.0
    WORKERS = 3
    STOP_WORKERS = 2
    QUEUE_LIMIT = 32             # waiting requests per pool; beyond: "busy"
    STOP_REQUESTS = ("stop", "shutdown")

    def __init__(self, path: str, handle):
        self.path = os.path.abspath(path)
        self.handle = handle
        self.lock = None
        self.sock = None
        self._ino = None             # the socket file we bound (dev, inode): only that one is ours to unlink
        self._thread = None
        self._closing = False
        self._conns = {}             # fd -> _Conn
        self._sel = None
        self._wake_r = self._wake_w = None
        self._replies = None         # (conn, reply) from the pools, written by the event loop
        self._pools = {}
        #: SCHED_FIFO priority for the socket's threads (0: SCHED_OTHER). A serving daemon whose
        #: loop runs SCHED_FIFO sets 1: a thread that holds the GIL must not be preempted by
        #: ordinary processes, or the loop waits for the GIL until that thread runs again
        self.priority = 0

    def open(self) -> "ControlSocket":
        folder = os.path.dirname(self.path)
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise ConfigError("serve.socket", f"cannot create the folder {folder}: {exc.strerror or exc}") from None
        # one daemon per socket: holding this lock makes a socket file there that nobody answers
        # on a stale one (its daemon is gone); one that answers is never taken over (another
        # program's, or a daemon whose lock file was deleted)
        self.lock = InstanceLock(os.path.join(folder, f".{os.path.basename(self.path)}.lock"),
                                 f"the control socket {self.path}").acquire()
        try:
            self._remove_stale()
        except ConfigError:
            self.lock.release()
            raise
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)      # created 0660: no window with wider permissions
        try:
            s.bind(self.path)
        except OSError as exc:
            s.close()
            self.lock.release()
            raise ConfigError("serve.socket", f"cannot bind {self.path}: {exc.strerror or exc}") from None
        finally:
            os.umask(old)
        os.chmod(self.path, 0o660)
        st = os.lstat(self.path)
        self._ino = (st.st_dev, st.st_ino)
        s.listen(socket.SOMAXCONN)   # the kernel's cap (4096): a burst of clients queues, not EAGAIN
        s.setblocking(False)
        self.sock = s
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._replies = queue.SimpleQueue()
        self._sel.register(s, selectors.EVENT_READ, "accept")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        for lane, n in (("stop", self.STOP_WORKERS), ("other", self.WORKERS)):
            self._pools[lane] = _Pool(f"control-{lane}", n, self.QUEUE_LIMIT, self._work, self._apply_priority)
        self._thread = threading.Thread(target=self._run, name="control-socket", daemon=True)
        self._thread.start()
        return self

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ConfigError("serve.socket", f"{self.path} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        probe.settimeout(1.0)
        try:
            probe.connect(self.path)
        except ConnectionRefusedError:
            pass                   # nobody listens: stale
        except OSError as exc:     # a full queue (EAGAIN), a timeout, no permission: someone may be there
            raise ConfigError("serve.socket", f"{self.path} may be in use (probing it: {exc.strerror or exc}); "
                                              "not taking it over") from None
        else:
            raise ConfigError("serve.socket", f"{self.path} is in use: a program answers on it (another "
                                              "daemon whose lock file was removed?); not taking it over")
        finally:
            probe.close()
        os.unlink(self.path)
        log.info("removed a stale control socket %s", self.path)

    # --- the event loop (its own thread) ---------------------------------------------
    def _apply_priority(self, current):
        """In the calling thread: take ``self.priority`` if it changed (returns the one taken)."""
        want = self.priority
        if want != current:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO if want > 0 else os.SCHED_OTHER, os.sched_param(want))
            except (OSError, AttributeError):
                pass
        return want

    def _run(self):
        sel = self._sel
        prio = 0
        while not self._closing:
            prio = self._apply_priority(prio)
            cpu0 = time.thread_time()
            self._round(sel)
            busy = time.thread_time() - cpu0
            if busy > 0.0005:       # a round of real work: keep to DUTY of a CPU
                time.sleep(min(0.05, busy * (1.0 / self.DUTY - 1.0)))

    def _round(self, sel):
        """One select and what came: accept, read, dispatch, write, drop the late."""
        now = time.monotonic()
        timeout = 0.25
        for c in self._conns.values():
            timeout = min(timeout, max(0.0, c.deadline - now))
        try:
            events = sel.select(timeout)
        except OSError:
            if self._closing:
                return
            time.sleep(0.01)
            return
        for key, mask in events:
            what = key.data
            if what == "accept":
                self._accept()
            elif what == "wake":
                self._drain_replies()
            elif mask & selectors.EVENT_READ:
                self._read(what)
            elif mask & selectors.EVENT_WRITE:
                self._write(what)
        now = time.monotonic()
        for c in [c for c in self._conns.values() if c.deadline < now]:
            self._drop(c)      # sent nothing in time, or does not read its reply

    def _accept(self):
        for _ in range(64):          # a burst at a time: the other clients get their turn
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:          # EMFILE and the like: drop the oldest idle one and go on
                self._evict()
                return
            conn.setblocking(False)
            if len(self._conns) >= self.MAX_CONNECTIONS:
                self._evict()
            c = _Conn(conn, time.monotonic())
            self._conns[c.fd] = c
            self._sel.register(conn, selectors.EVENT_READ, c)

    def _evict(self):
        """Room for a new client: close the oldest that has not sent its request yet."""
        waiting = [c for c in self._conns.values() if not c.dispatched]
        if waiting:
            self._drop(min(waiting, key=lambda c: c.since))

    def _drop(self, c):
        if self._conns.get(c.fd) is c:
            del self._conns[c.fd]
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError, OSError):
            pass
        c.sock.close()

    def _read(self, c):
        try:
            chunk = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        c.inbuf += chunk
        if chunk and b"\n" not in c.inbuf and len(c.inbuf) <= MAX_REQUEST_BYTES:
            return
        self._sel.unregister(c.sock)   # no more reading: the reply is written when it comes
        c.dispatched = True
        c.deadline = time.monotonic() + 600.0   # the pools' own work sets the reply's deadline
        if len(c.inbuf) > MAX_REQUEST_BYTES:
            return self._reply(c, {"ok": False, "reason": f"request larger than {MAX_REQUEST_BYTES} bytes"})
        try:
            request = json.loads(c.inbuf.split(b"\n", 1)[0].decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            return self._reply(c, {"ok": False, "reason": f"not a JSON request: {exc}"})
        except RecursionError:
            return self._reply(c, {"ok": False, "reason": "not a JSON request: nested too deeply"})
        kind = request.get("request") if isinstance(request, dict) else None
        if kind not in ("start", "stop", "reset", "shutdown"):
            return self._reply(c, self.handle(request))   # status (and the refusals): at once
        pool = self._pools["stop" if kind in self.STOP_REQUESTS else "other"]
        if not pool.put((c, request)):
            self._reply(c, {"ok": False, "busy": True, "state": None,
                            "reason": f"{pool.waiting()} requests waiting; try again"})

    def _work(self, item):
        """A pool's thread: the request's work, then the reply to the event loop."""
        c, request = item
        try:
            reply = self.handle(request)
        except BaseException as exc:   # handle answers for itself; this is the last resort
            reply = {"ok": False, "reason": f"internal error: {type(exc).__name__}"}
        self._replies.put((c, reply))
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass                     # the wake-up pipe is full: the loop is awake anyway

    def _drain_replies(self):
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError, OSError):
            pass
        while True:
            try:
                c, reply = self._replies.get_nowait()
            except Exception:
                return
            if self._conns.get(c.fd) is c:    # still open (not dropped at its deadline)
                self._reply(c, reply)

    def _reply(self, c, reply):
        try:
            c.out = json.dumps(jsonable(reply)).encode() + b"\n"
        except (RecursionError, OverflowError, ValueError, TypeError) as exc:
            c.out = json.dumps({"ok": False, "reason": f"internal error: {type(exc).__name__}"}).encode() + b"\n"
        c.deadline = time.monotonic() + self.REPLY_DEADLINE_S
        try:
            self._sel.register(c.sock, selectors.EVENT_WRITE, c)
        except (KeyError, ValueError):
            self._sel.modify(c.sock, selectors.EVENT_WRITE, c)
        self._write(c)

    def _write(self, c):
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)            # the client went away
            return
        c.out = c.out[n:]
        if not c.out:
            self._drop(c)

    def threads(self) -> int:
        """The threads the socket uses (the event loop and its pools): fixed."""
        return 1 + sum(p.size for p in self._pools.values())

    def close(self):
        self._closing = True
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(2.0)
        for p in self._pools.values():
            p.close()
        for c in list(self._conns.values()):
            self._drop(c)
        if self.sock is not None:
            try:
                self.sock.close()
            finally:
                self.sock = None
                self._unlink_ours()
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._sel is not None:
            self._sel.close()
        if self.lock is not None:
            self.lock.release()

    def _unlink_ours(self):
        """Remove the socket file only if it is still the one this daemon bound."""
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._ino:
                os.unlink(self.path)
        except OSError:
            pass


class _Pool:
    """A fixed number of threads taking work from one bounded queue (``put`` says False when
    it is full)."""

    def __init__(self, name, size, limit, work, priority=None):
        self.size, self.limit, self.work, self.priority = size, limit, work, priority
        self.q = queue.Queue()
        self._busy = 0
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(size)]
        for th in self.threads:
            th.start()

    def waiting(self) -> int:
        return self.q.qsize()

    def put(self, item) -> bool:
        if self.q.qsize() >= self.limit:
            return False
        self.q.put(item)
        return True

    def _run(self):
        prio = 0
        while True:
            item = self.q.get()
            if item is None:
                return
            if self.priority is not None:
                prio = self.priority(prio)
            self.work(item)

    def close(self):
        for _ in self.threads:
            self.q.put(None)


class LiveBridge:
    """The live view's process for the daemon's life (:mod:`epneu_rt.record.bridge`): the
    Foxglove server, the state on /epneu/status, the requests as services; the experiments'
    writers forward their messages to it. Never needed for control: if it cannot start or
    dies, the daemon goes on (one warning line)."""

    START_TIMEOUT_S = 60.0

    def __init__(self, proc, url, services, forward):
        self.proc, self.url, self.services, self.forward = proc, url, services, forward
        self._warned = False

    @classmethod
    def start(cls, cfg, control_path):
        from .record.bridge import forward_path, services_allowed

        lc = cfg["live"]
        services = services_allowed(lc["services"], lc["bind"])
        forward = forward_path(control_path)
        opts = {"bind": lc["bind"], "port": lc["port"], "services": services, "control": control_path,
                "forward": forward, "ppid": os.getpid()}
        # like the recorder's writer: this same source tree, installed or not
        src_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ)
        env["PYTHONPATH"] = src_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            proc = subprocess.Popen([sys.executable, "-m", "epneu_rt.record.bridge"], cwd=src_root, env=env,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
            proc.stdin.write(json.dumps(opts).encode() + b"\n")
            proc.stdin.close()
        except OSError as exc:
            log.warning("live view off: cannot start its process (%s); the daemon serves without it", exc)
            return None
        line = b""
        end = time.monotonic() + cls.START_TIMEOUT_S
        while b"\n" not in line and time.monotonic() < end:
            r, _, _ = select.select([proc.stdout], [], [], 0.5)
            if r:
                chunk = os.read(proc.stdout.fileno(), 4096)
                if not chunk:
                    break
                line += chunk
        words = line.decode(errors="replace").split()
        if not words or words[0] != "READY":
            log.warning("live view off: its process did not start (%s); the daemon serves without it",
                        " ".join(words) or "no answer")
            cls._end(proc)
            return None
        url = words[1]
        log.info("live view: %s (Foxglove: Open connection, Foxglove WebSocket; services %s; docs/live.md)",
                 url, "on" if services else "off")
        return cls(proc, url, services, forward)

    def alive(self) -> bool:
        if self.proc.poll() is None:
            return True
        if not self._warned:
            self._warned = True
            log.warning("live view: its process ended (exit %s); the daemon goes on without it", self.proc.returncode)
        return False

    @staticmethod
    def _end(proc, timeout=3.0):
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()

    def close(self):
        self._end(self.proc)


def serve_main(cfg, source, stop) -> int:
    """``epneu-run --serve``: exit 0 after ``shutdown`` or a stop signal (a running
    experiment stopped safely, its log closed and its summary written), 2 bad configuration
    or the socket or bench in use, 1 the bench could not be opened."""
    from hal import HalError

    from .runtime.sdnotify import Notifier

    if cfg["loop"]["mode"] == "fast":
        print("epneu-run: config error: loop.mode: --serve runs in real time (fast mode is for one run)",
              file=sys.stderr)
        return EXIT_CONFIG
    if cfg["safety"]["safe_voltage"] != 0.0:
        # idle writes u = 0, i.e. u_P = u_N = 0 V: the safe state only where 0 V is the valves'
        # closed centre. A valve whose neutral is elsewhere would be driven open between
        # experiments, so refuse it until idle writes the safe value itself.
        print("epneu-run: config error: safety.safe_voltage: --serve idles at 0 V on both valves; "
              f"a safe value of {cfg['safety']['safe_voltage']:g} V is not supported in serve mode",
              file=sys.stderr)
        return EXIT_CONFIG
    server = Server(cfg, source, stop)
    try:
        session.check_paths(cfg, None)   # the experiments' logs go beside record.path
        locks = session.acquire_locks(cfg)
    except (ConfigError, LockHeld) as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    control = None
    try:
        try:
            control = ControlSocket(cfg["serve"]["socket"], server.handle).open()
        except (ConfigError, LockHeld) as exc:
            print(f"epneu-run: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        return _serve(server, control, stop, HalError, Notifier)
    finally:
        if control is not None:
            control.close()
        for lock in locks:
            lock.release()


def _serve(server, control, stop, HalError, Notifier) -> int:
    cfg = server.cfg
    notifier = server.notifier = Notifier(unset_environment=True)   # before any child process
    # the prediction's worker: spawned now, before the loop thread asks for SCHED_FIFO
    server.pool = _prediction_pool()
    try:
        server.pool.submit(_warm).result(timeout=120)
        backend = server.backend = build_backend(cfg)
        server.shift = ShiftedBackend(backend)
        try:
            backend.open()
            backend.safe_state()
        except HalError as exc:
            print(f"epneu-run: cannot open the bench ({cfg['hal']['backend']}): {exc}", file=sys.stderr)
            return EXIT_ERROR
        stop.attach(server)
        try:
            if stop.requested:
                return EXIT_OK
            if session.live_enabled(cfg):   # the bench safe first; before the loop thread asks for SCHED_FIFO
                server.live = LiveBridge.start(cfg, control.path)
            from . import _build
            from .realtime import RealtimeSetup

            log.info("%s", _build.summary())
            server.rt_setup = RealtimeSetup.from_loop_section(cfg["loop"])
            if cfg["loop"]["cpu"] is not None:
                try:
                    os.sched_setaffinity(0, {cfg["loop"]["cpu"]})
                except (OSError, AttributeError):
                    pass
            server.rt_setup.apply()   # this (the loop's) thread only
            if "sched_fifo" in server.rt_setup.granted:
                control.priority = 1    # the socket's threads: below the loop, above ordinary processes
            sys.setswitchinterval(0.0005)   # a request thread holds the GIL at most 0.5 ms at a time
            gc.collect()
            gc.freeze()
            gc.disable()   # no collector pauses in the loop; each experiment's end collects
            try:
                backend.sync(max(1.0, cfg["loop"]["trigger_timeout_s"]))
            except HalError as exc:   # the first cycle's read reports the bench's state
                log.warning("bench sync before the first cycle failed: %s", exc)
            notifier.ready(status="idle")
            log.info("serving on %s (pid %d): idle, outputs at %g V", control.path, os.getpid(),
                     cfg["safety"]["safe_voltage"])
            server.loop()
        finally:
            notifier.stopping()
            for th in server._finishers:
                th.join(30.0)
            gc.enable()
            if server.rt_setup is not None:
                server.rt_setup.undo()
            try:
                backend.close()
            except HalError as exc:
                log.error("closing the bench: %s", exc)
        tr = server._transitions()
        log.info("shut down (%s): %d cycles, %d transitions, max %s cycles missed in one", server._shutdown,
                 server.cycles, tr["count"], tr["max_missed_cycles"])
        print(f"epneu-run --serve: stopped ({server._shutdown}): {server.cycles} cycles, "
              f"{tr['count']} transitions (max {tr['max_missed_cycles']} cycles missed)", flush=True)
        return EXIT_OK
    finally:
        server.pool.shutdown(wait=False, cancel_futures=True)
        if server.live is not None:
            server.live.close()

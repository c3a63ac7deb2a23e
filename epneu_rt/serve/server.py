"""The daemon's state machine (:class:`Server`): requests in, the one loop's segments
switched (``idle -> arming -> running -> stopping -> idle``; ``faulted`` until ``reset``).

:meth:`Server.handle` takes one request and answers it, from any thread. It never touches
the bench: it changes the state under a lock and asks the loop for a switch at its next cycle
boundary (``Runtime.switch``, ``Runtime.end_segment``); the loop's own thread does the rest.
A ``start`` arms in the calling thread (overrides validated by the same schema as ``--set``,
the controller built and designed on the latest idle sample) and in the prediction's worker
process, while the idle segment keeps the bench safe; refusals are replies and never change
the state. An experiment's end (its duration, a stop, a fault) switches the loop to the idle
segment built when it armed; a thread of its own then closes its log and writes its summary.

Over 500 lines, for a reason: one class, whose requests, arming and finishing share its lock
and its state; split, each part would reach into the others' fields.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import os
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from datetime import datetime, timezone

from .. import arming, session
from .. import config as config_mod
from ..assemble import build_controller
from ..errors import ConfigError, DesignError
from ..record import jsonable
from ..runtime.locks import InstanceLock, LockHeld, output_lock_path
from ..runtime.segment import Segment
from .prediction import predict, prediction_pool
from .segments import Experiment, idle_segment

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


class Server:
    """The bench service (module docstring). ``source``: where each experiment's configuration
    comes from (the daemon's files and overrides, :class:`epneu_rt.session.ConfigSource`); its
    paths, recorder and summary are the session's, as a plain ``epneu-run``'s. ``runtime``:
    the one loop (:mod:`epneu_rt.serve.bootstrap` makes it, on the daemon's open backend)."""

    def __init__(self, cfg, source, stop):
        self.cfg, self.source, self.stop = cfg, source, stop
        self.period = 1.0 / cfg["loop"]["rate_hz"]
        self._lock = threading.RLock()
        self._state = "starting"    # until the idle segment's first cycle
        self._shutdown = None       # the reason, once asked
        self._exp = None            # the experiment running (or stopping)
        self._last = None           # how the last experiment ended
        self._n = 0
        self._finishers = []
        self.runtime = None
        self.backend = None
        self.notifier = None
        self.pool = None
        self.live = None            # the live view's bridge process (LiveBridge), when serving
        # between experiments the load is not commanded (0 N): its reference starts with each
        # experiment's t = 0 (issue 27; the segment's LoadReference)
        self.idle_cfg = config_mod.replace(cfg, {"safety": {"on_fault": "stay"}, "load": {"enabled": False}})

    def new_idle(self) -> Segment:
        return idle_segment(self.idle_cfg)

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
            rt = self.runtime
            seg = rt.seg if rt is not None else None
            if self._state == "starting" and seg is not None and seg.started.is_set():
                self._state = "idle"
            if self._state == "idle" and seg is not None and seg.kind == "idle" and seg.sup.faulted:
                return "faulted"
            return self._state

    def _fault(self):
        rt = self.runtime
        seg = rt.seg if rt is not None else None
        if seg is None or not seg.sup.faulted:
            return None
        t, kind, detail = seg.sup.fault
        return {"t": t, "kind": kind, "detail": jsonable(detail)}

    def _req_status(self, request) -> dict:
        with self._lock:
            rt, exp = self.runtime, self._exp
            seg = rt.seg if rt is not None else None
            running = rt is not None and rt.clock is not None
            out = {"ok": True, "state": self.state(), "pid": os.getpid(),
                   "cycles": rt.total_cycles() if rt is not None else 0, "fault": self._fault(),
                   "transitions": self._transitions(), "last": self._last, "experiment": None,
                   "time_s": rt.loop_time() if rt is not None else 0.0, "live": self._live_status(),
                   "segment": None if not running else {
                       "kind": seg.kind, "cycles": rt.cycles_of(seg), "overruns": rt.segment_overruns()}}
            out["bench"] = self._bench_status(rt) if running else None
            if exp is not None and exp.segment is not None:
                s = exp.segment
                current = s is rt.seg
                out["experiment"] = {"id": exp.id, "mcap": exp.mcap, "summary": exp.summary_path,
                                     "t": rt.cycles_of(s) * s.period, "duration": exp.cfg["loop"]["duration"],
                                     "overrides": exp.sets, "faults": len(s.sup.faults),
                                     "record_failure": jsonable(rt.record_failure if current else s.record_failure)}
            return out

    def _bench_status(self, rt):
        """The last sample (position m, pressures Pa) and the command written after it (V:
        u and the valves' u_P, u_N; the safe value while faulted), or None before the first."""
        seg, ctl = rt.seg, rt.ctl
        m = rt.last_sample()
        if m is None:
            return None
        if rt.sup.faulted:
            u, u_P = 0.0, rt.safe_v
            u_N = u_P
        else:
            u = ctl.u
            u_P, u_N = u, -u
        return {"t": m.t, "position": m.position, "p_P": m.p_P, "p_N": m.p_N, "u": u, "u_P": u_P, "u_N": u_N,
                "idle": self.cfg["serve"]["idle"] if seg.kind == "idle" else None,
                "hold_position": getattr(ctl, "y_hold", None)}

    def _live_status(self):
        b = self.live
        if b is None or not b.alive():
            return None
        return {"url": b.url, "services": b.services}

    def _live_forward(self):
        """An experiment writer's live-view options: forward to the bridge, or none."""
        b = self.live
        return {"forward": b.forward} if b is not None and b.alive() else None


    def _transitions(self) -> dict:
        rt = self.runtime
        tr = list(rt.transitions) if rt is not None else []
        missed = [m for _, _, m in tr]
        return {"count": rt.n_transitions if rt is not None else 0,
                "max_missed_cycles": max(missed) if missed else None,
                "last_missed_cycles": missed[-1] if missed else None,
                "recent": [list(t) for t in tr[-10:]]}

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
            seg = exp.segment
            with self._lock:
                rt = self.runtime
                cur = rt.seg
                if self._shutdown:
                    raise Refused("the daemon is shutting down")
                if cur.kind != "idle" or cur.sup.faulted:
                    raise Refused("a fault latched while arming: " + json.dumps(self._fault()))
                exp.wall0 = time.perf_counter()
                if not rt.switch(seg):      # applied at the top of the loop's next cycle
                    raise Refused("the daemon is shutting down")
                self._n = n
                self._state = "running"
                self._exp = exp
                th = threading.Thread(target=self._finisher, args=(exp,), name=f"finish-{exp.id}", daemon=True)
                self._finishers = [f for f in self._finishers if f.is_alive()] + [th]
            th.start()
        except BaseException:
            with self._lock:
                if self._state == "arming":
                    self._state = "idle"
            if exp is not None:
                self._discard(exp)
            raise
        seg.started.wait(30.0)
        if seg.refused is not None:   # never ran: a fault at the switch, or the daemon shut down
            exp.done.wait(30.0)
            reason = ("the daemon shut down before the experiment started" if self._shutdown else
                      "a fault latched while arming: " + json.dumps(self._fault()))
            return {"ok": False, "state": self.state(), "reason": reason, **(exp.result or {})}
        d = seg.design
        self.notifier.status(f"running experiment {exp.id}")
        log.info("experiment %s started: %s (overrides %s)", exp.id, exp.mcap, exp.sets)
        return {"ok": True, "state": self.state(), "experiment": exp.id, "mcap": exp.mcap,
                "summary": exp.summary_path, "duration": exp.cfg["loop"]["duration"],
                "design": {"tf": d["tf"], "x0": d["x0"]}, "arming": exp.pred,
                "transition_missed_cycles": seg.missed_before}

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
        # a fault ends the experiment; the idle segment after it starts with that fault latched
        exp.segment = Segment("experiment", cfg, ctl, exp.recorder, name=exp.id, exit_on_fault=True,
                              then=self.new_idle(), design=design, m0=m, armed_at=t_design,
                              stop_row=False)   # an experiment's log: its cycles, rows == cycles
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
            verdict, pred = self.pool.submit(predict, config_mod.as_dict(cfg), cfg.get("_base_dir"),
                                             initial).result(timeout=300)
        except BrokenProcessPool:   # the worker died (killed?): a new one for the next start
            self.pool = prediction_pool()
            raise Refused("the arming prediction's worker process died; start again") from None
        if verdict != "ok":
            raise Refused(pred)
        return pred


    def _latest_sample(self):
        seg = self.runtime.seg if self.runtime is not None else None
        m = seg.ctl.m_last if seg is not None and seg.kind == "idle" else None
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
            self.runtime.end_segment("stop", exp.segment)   # False: it ended by itself meanwhile
        exp.done.wait(60.0)
        return {"ok": True, "state": self.state(), **(exp.result or {"experiment": exp.id})}

    def _req_reset(self, request) -> dict:
        with self._lock:
            st = self.state()
            if st != "faulted":
                raise Refused(f"nothing to reset: the daemon is {st}")
            new = self.new_idle()
            if not self.runtime.switch(new, clears_fault=True):
                raise Refused("the daemon is shutting down")
        # the reply tells whether the fault is gone: the new idle segment's first cycles
        deadline = time.monotonic() + 30.0
        rt = self.runtime
        while time.monotonic() < deadline and not new.ended.is_set():
            if new.started.is_set() and (rt.cycles_of(new) >= RESET_SETTLE_CYCLES or new.sup.faulted):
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
        """A stop signal or ``shutdown``: end the running experiment safely, then the daemon
        (the loop ends after its current cycle)."""
        with self._lock:
            if self._shutdown is None:
                self._shutdown = reason
            rt = self.runtime
        if rt is not None:
            rt.request_stop(reason)

    # --- an experiment's end (its own thread) -------------------------------------------
    def _finisher(self, exp):
        """Waits for the experiment's segment to end (the loop has switched to the idle one
        after it), then closes its log and writes its summary while the idle segment runs."""
        exp.segment.ended.wait()
        with self._lock:
            if self._exp is exp and self._state == "running":
                self._state = "stopping"
        try:
            if exp.segment.refused is not None and not self._shutdown:
                self._discard(exp)          # never ran: nothing to summarise
                with self._lock:
                    if self._exp is exp:
                        self._exp = None
                    self._state = "idle"
                exp.done.set()
                return
            self._finish(exp)
        except Exception:
            log.exception("finishing experiment %s", exp.id)
            exp.done.set()

    def _finish(self, exp) -> None:
        """An experiment's loop ended (outputs safe): close its log, write its summary."""
        seg = exp.segment
        wall = time.perf_counter() - exp.wall0
        try:
            rec_stats = exp.recorder.close() if exp.recorder is not None else {"path": None, "messages": 0}
        except Exception as exc:
            log.exception("closing the log of %s", exp.id)
            rec_stats = {"path": exp.mcap, "messages": 0, "error": f"{type(exc).__name__}: {exc}"}
        if exp.lock is not None:
            _release_removing(exp.lock)
        after = seg.then
        # the segment's results (the loop filled them in when it ended) stand for a Runtime's
        summary = session.build_summary(exp.cfg, seg, seg.design, exp.pred, wall, rec_stats, self.backend.stats())
        summary.serve = {"experiment": exp.id, "overrides": exp.sets, "duration": exp.cfg["loop"]["duration"],
                         "predicted_x0": exp.predicted_x0,
                         "transition_in_missed_cycles": seg.missed_before if seg.ran else None,
                         "transition_out_missed_cycles": after.missed_before if after.ran else None,
                         "transition_in_switch_us": seg.switch_us if seg.ran else None}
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
                      "stop_reason": seg.stop_reason, "cycles": seg.cycles, "faults": len(faults),
                      "fault": faults[0] if faults else None, "record": jsonable(summary.record),
                      "log_complete": not summary.log_incomplete(),
                      "exit_code": code, "summary_error": error}
        log.info("experiment %s ended (%s): %d cycles, %d faults", exp.id, seg.stop_reason, seg.cycles, len(faults))
        with self._lock:
            self._last = exp.result
            if self._exp is exp:
                self._exp = None
            if self._state == "stopping":
                self._state = "idle"
        self.notifier.status("faulted" if self.state() == "faulted" else "idle")
        exp.done.set()
        gc.collect()



"""The 1 kHz control loop: one loop body for every clock.

The run, top to bottom in :meth:`Runtime.run`::

    clock.start()
    while k := clock.next() >= 0:       # wait for cycle k (deadline, sensor frame, or none)
        read -> supervise -> estimate+control -> saturate -> write -> record
        -> watchdog -> backend's after-cycle work                      (Runtime._cycle)

The clock is a policy object (:mod:`epneu_rt.runtime.clocks`): ``TimerClock`` (absolute
deadlines on CLOCK_MONOTONIC, an optional busy-wait tail ``loop.busy_wait_us``, missed
deadlines skipped and counted as overruns), ``TriggerClock`` (one cycle per sensor frame,
``loop.trigger: sensor_frame``) or ``SimClock`` (simulated time, ``loop.mode: fast``, sim
backend only). Under ``loop.overrun_policy: fault`` a streak of ``loop.overrun_fault_streak``
missed cycles latches a fault. Wake-up latency = wake time - deadline; compute time = read
start -> write end.

Faults: one place (:meth:`Runtime._fault_from`) maps an exception from the backend or the
controller to a fault kind (a ``HalError``'s own ``kind``; ``backend_error`` or
``internal_error`` otherwise), and one place (:meth:`Runtime._latch`) latches it, drives
the outputs to the safe value the same cycle, logs and records it.

Modes: ``realtime`` (wall clock; SCHED_FIFO, mlockall and CPU affinity when permitted,
warning when not) and ``fast`` (simulated time, sim backend only: no sleeping, the backend's
world advances one period per cycle).

The hot path does no file I/O and no string formatting: the recorder's sink takes the row
as one typed call (its writer runs elsewhere), timing goes into fixed histograms, faults are
formatted only when they happen. The compiled cycle runs no Python bytecode, so the loop runs
pending signal handlers itself, once a cycle (a stop signal ends the run after that cycle).
"""
from __future__ import annotations

import gc
import logging
import math
import time

import cython

from hal.base import HalError, Measurement

from ..realtime import RealtimeSetup
from ..record import fields as F
from ..record import jsonable
from ..record.producer import sink_for
from .clocks import SimClock, TimerClock, TriggerClock
from .load import LoadReference
from .metrics import OnlineStats
from .supervisor import Supervisor

if cython.compiled:  # the compiled cycle runs no bytecode, where Python would run pending handlers
    from cython.cimports.cpython.exc import PyErr_CheckSignals
else:
    def PyErr_CheckSignals():
        return 0

log = logging.getLogger("epneu_rt.runtime.loop")

#: seconds from the design (arming's measurement of x(0)) to the first cycle: over this, in a
#: wall-clock run on the timer, the bench has been left to itself too long for that design
#: and the first cycle latches ``start_delay`` (safe); over START_DELAY_WARN_S it is logged
START_DELAY_LIMIT_S = 5.0
START_DELAY_WARN_S = 1.0

#: s of loop time between two looks at the recorder (its writer failed, died, stuck?)
RECORD_CHECK_S = 0.1

# the flag bits the cycle sets, as C constants of the compiled build (loop.pxd)
_FLAG_OVERRUN, _FLAG_STALE, _FLAG_FAULTED = F.FLAG_OVERRUN, F.FLAG_STALE, F.FLAG_FAULTED
_FLAG_SATURATED, _FLAG_AFTER_TF = F.FLAG_SATURATED, F.FLAG_AFTER_TF

HIST_BINS = 20000  # 1 us bins up to 20 ms; beyond goes into the last bin (max is kept exactly)


class Histogram:
    """Fixed-size latency histogram in microseconds: no allocation per sample."""

    __slots__ = ("bins", "n", "max", "total")

    def __init__(self):
        self.bins = [0] * HIST_BINS
        self.n = 0
        self.max = 0.0
        self.total = 0.0

    def add(self, us):
        i = int(us)
        if i < 0:
            i = 0
        elif i >= HIST_BINS:
            i = HIST_BINS - 1
        self.bins[i] += 1
        self.n += 1
        self.total += us
        if us > self.max:
            self.max = us

    def percentile(self, q: float) -> float | None:
        if self.n == 0:
            return None
        target = q / 100.0 * self.n
        acc = 0
        for i, c in enumerate(self.bins):
            acc += c
            if acc >= target and c:
                return min(i + 0.5, self.max)
        return self.max

    def summary(self) -> dict:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "p999": self.percentile(99.9),
                "max": self.max if self.n else None, "mean": self.total / self.n if self.n else None}


class Runtime:
    """Runs one experiment: arm, cycle until the duration ends or a signal, stop safely."""

    def __init__(self, cfg, backend, controller, recorder=None, notifier=None):
        self.cfg = cfg
        self.hal = backend
        self.ctl = controller
        self.rec = recorder
        self.sink = None                # where the loop puts each row: the recorder's (_loop() sets it)
        self.notifier = notifier
        self._watchdog = None           # notifier.watchdog while it has one (_loop() sets it)
        lc = cfg["loop"]
        self.mode = lc["mode"]
        self.period = 1.0 / lc["rate_hz"]
        self.duration = lc["duration"]
        self.trigger = lc["trigger"]
        self.busy_wait = lc["busy_wait_us"] * 1e-6
        self.trigger_timeout = lc["trigger_timeout_s"]
        self.overrun_fault = lc["overrun_policy"] == "fault"
        self.overrun_streak_limit = lc["overrun_fault_streak"]
        self.safe_v = cfg["safety"]["safe_voltage"]
        # the perturbation actuator (load.enabled): its force reference F_ext,ref(t) from the
        # experiment's t = 0, written with the valves' commands; 0 N in the safe state
        self.load_on = bool(cfg["load"]["enabled"])
        self.load_ref = LoadReference(cfg["disturbance"]) if self.load_on else None
        self.exit_on_fault = cfg["safety"]["on_fault"] == "exit"
        self.sup = Supervisor(cfg)
        self.compute = Histogram()
        self.wakeup = Histogram()
        self.cycles = 0
        self.overruns = 0               # from the clock, after run()
        self.max_overrun_streak = 0
        self.clock = None
        self._armed_at = 0.0
        self.start_delay_s = -1.0       # design -> first cycle, s (-1: no cycle ran)
        self.sync_timeout = max(1.0, lc["trigger_timeout_s"])   # s, for a fresh sample before the first cycle
        self.progress = None            # called with the cycle index every progress_every cycles
        self.progress_every = 1000
        self.stop_reason = None
        self._stop = False
        self.design = None
        self.m0 = None
        self.loop_wall_s = 0.0          # wall time of the last run()'s cycles
        self._last_seq = None           # seq of the last sample (a repeat is flagged stale)
        self._last_fault = (None, -1e9)  # (kind, t) of the last fault logged
        self.repeated_faults = 0        # faults repeated while latched, counted but not logged
        self.rt = RealtimeSetup.from_loop_section(lc)
        # recording failures (issue 13): looked for every RECORD_CHECK_S of loop time
        self.rec_check_every = max(1, int(round(RECORD_CHECK_S / self.period)))
        self.record_on_error_safe = cfg["record"].get("on_error", "safe") == "safe"
        self.record_failure = None      # {"t", "reason", "policy"} once the recording failed
        self._last_t = -1.0             # loop time of the last cycle (-1: none ran)
        self._last_m = None             # the last cycle's sample (repeated in the stop row)
        self.stop_rows = 0              # rows recorded after the last cycle (the safe write)
        # tracking figures in constant memory (true position where the backend knows it)
        self.stats = OnlineStats(controller.tf, self.period, cfg["limits"]["u_max"])

    # --- control of the run ---------------------------------------------------
    def request_stop(self, reason: str = "signal") -> None:
        """Stop after the current cycle (epneu_rt.runtime.signals.StopRequest calls it)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop = True

    def arm(self) -> dict:
        """Open the bench, read x(0), design the nominal trajectory. Outputs stay safe."""
        self.hal.open()
        self._safe()
        m0 = self.hal.read(0.0)
        self.m0 = m0
        self.design = self.ctl.arm(0.0, m0)
        self._armed_at = time.monotonic()
        return self.design

    # --- the loop ---------------------------------------------------------------
    def make_clock(self, n_max=None) -> SimClock:
        """The clock the configuration asks for (``loop.mode``, ``loop.trigger``)."""
        if self.mode == "fast":
            # an injected stall of the loop (sim.faults kind stall) in simulated time
            stalls = [(int(round(f["start"] / self.period)), int(round(f["duration"] / self.period)))
                      for f in self.cfg.get("sim", {}).get("faults", ()) if f["kind"] == "stall"]
            return SimClock(n_max, stalls)
        if self.trigger == "sensor_frame":
            return TriggerClock(self.hal, self.period, self.trigger_timeout, n_max)
        return TimerClock(self.period, n_max, self.busy_wait)

    def run(self) -> None:
        fast = self.mode == "fast"
        n_max = int(round(self.duration / self.period)) if self.duration > 0 else None
        clock = self.clock = self.make_clock(n_max)
        if not fast:
            self.rt.apply()
            self._sync()
        gc.collect()
        gc.disable()  # no collector pauses inside the loop; the cycle allocates no reference cycles
        t_start = time.perf_counter()
        try:
            self._loop(clock)
        finally:
            self.loop_wall_s = time.perf_counter() - t_start   # the cycles only, not the set-up
            self.overruns = clock.overruns
            self.max_overrun_streak = clock.max_streak
            gc.enable()
            t_safe = time.perf_counter()
            self._safe()
            self._record_stop((time.perf_counter() - t_safe) * 1e6)
            if not fast:
                self.rt.undo()
        if self.stop_reason is None:
            self.stop_reason = "duration"

    def _loop(self, clock):
        """The one loop: the clock says when (and how) cycle k runs; the cycle does the rest."""
        period = self.period
        perf = time.perf_counter
        sup = self.sup
        check_every = self.rec_check_every
        check_in = check_every
        # where the rows go (the recorder's sink), and the watchdog's ping or None where there is
        # none (fixed when the notifier is made): here, for run() and a serving daemon's segments
        self.sink = sink_for(self.rec)
        nt = self.notifier
        self._watchdog = nt.watchdog if nt is not None and getattr(nt, "watchdog_enabled", True) else None
        clock.start()
        while not self._stop:
            k = clock.next()
            if k < 0:
                break
            t0 = perf()
            t = k * period
            flags = 0
            if self.start_delay_s < 0.0:
                self._first_cycle(t)
            if clock.streak:
                flags = F.FLAG_OVERRUN
                if (clock.missed and self.overrun_fault and clock.streak >= self.overrun_streak_limit
                        and not sup.faulted):
                    self._latch(t, "overrun", missed_cycles=clock.streak, late_s=clock.late_s)
            if not clock.fresh:
                # no new sample: the cycle writes the safe value and logs the event
                flags |= F.FLAG_STALE
                if clock.error is not None:
                    self._fault_from(t, clock.error)
                if not sup.faulted:
                    self._latch(t, "sensor_stale", waited_s=self.trigger_timeout)
            self._cycle(t, k, t0, clock.late_s * 1e6, flags)
            self._last_t = t
            if self.progress is not None and k % self.progress_every == 0:
                self.progress(k)
            check_in -= 1
            if check_in <= 0:          # slow path, every rec_check_every cycles
                check_in = check_every
                if self.rec is not None:
                    self._check_recorder(t)
            # a stop signal's handler (StopRequest) runs here, once a cycle and in the order the
            # signals came: the loop ends after this cycle, with the first signal as the reason
            PyErr_CheckSignals()

    def _cycle(self, t, k, t0, wake_us, flags=0):
        """read -> supervise -> control -> saturate -> write -> record. Never raises."""
        hal, ctl, sup = self.hal, self.ctl, self.sup
        safe = self.safe_v
        u = 0.0
        m = None
        f_ref = self.load_ref.force(t) if self.load_on else math.nan   # N, beside the position reference
        try:
            got = hal.read(t)
            if not isinstance(got, Measurement):  # the contract; the compiled stages take nothing else
                raise TypeError(f"read() returned {type(got).__name__}, not hal.base.Measurement")
            m = got
        except Exception as exc:  # a backend bug must not take the daemon down with valves open
            self._fault_from(t, exc)
        if not sup.faulted and m is not None and sup.check_measurement(t, m) is not None:
            self._latched_by_supervisor()
        if not sup.faulted:
            try:
                u = ctl.step(t, m)
            except Exception as exc:  # a bug or a math domain error must not leave the valves open
                self._fault_from(t, exc, "internal_error")
            else:
                if sup.check_control(t, ctl, u) is not None:
                    self._latched_by_supervisor()
        if sup.faulted:
            u_P = u_N = safe
            u = 0.0
            f_cmd = 0.0             # the load stops pushing in the same write as the valves close
            ctl.applied(0.0)
            flags |= _FLAG_FAULTED
        else:
            u_P, u_N = u, -u
            f_cmd = f_ref if self.load_on else 0.0
        try:
            hal.write(u_P, u_N, t, f_cmd)
        except Exception as exc:
            self._fault_from(t, exc)
        compute_us = (time.perf_counter() - t0) * 1e6
        self.compute.add(compute_us)
        self.wakeup.add(wake_us)
        self.cycles += 1
        if ctl.saturated:
            flags |= _FLAG_SATURATED
        if ctl.after_tf:
            flags |= _FLAG_AFTER_TF
        if m is None:
            m_seq, y, y_true, pP, pN, f_ext = -1, math.nan, math.nan, math.nan, math.nan, math.nan
        else:
            m_seq, y, y_true, pP, pN, f_ext = m.seq, m.position, m.true_position, m.p_P, m.p_N, m.load_force
            if self._last_seq == m_seq:
                flags |= _FLAG_STALE
            self._last_seq = m_seq
        self._last_m = m
        self.stats.add(k, t, (y_true if y_true == y_true else y) - ctl.y_ref, u)
        if self.load_on:
            self.stats.add_load(f_cmd, f_ext)
        if self.sink is not None:      # one typed call: no tuple (epneu_rt/record/producer.py)
            self.sink.put(t, m_seq, y, y_true, ctl.y_ref, ctl.sigma, ctl.sigma_dot, ctl.sigma_ddot, ctl.v_hat,
                          pP, pN, u, u_P, u_N, ctl.u_n, ctl.u_d, ctl.delta_hat, ctl.sigma_star, flags,
                          compute_us, wake_us, f_cmd if self.load_on else math.nan, f_ext)
        if self._watchdog is not None and not (flags & _FLAG_OVERRUN):
            self._watchdog()
        try:
            hal.after_cycle(t)
        except Exception as exc:
            if not sup.faulted:
                self._fault_from(t, exc)
        if sup.faulted and self.exit_on_fault:
            self.request_stop("fault")

    def _check_recorder(self, t):
        """The recording failed (writer error such as ENOSPC, writer dead or stuck)? One log
        line, then ``record.on_error``: ``safe`` latches ``record_failed`` (outputs to the safe
        value this cycle) and ends the run; ``continue`` keeps controlling, rows counted lost."""
        check = getattr(self.rec, "check", None)     # in-memory recorders cannot fail
        reason = check() if check is not None else None
        if reason is None:
            return
        policy = "safe" if self.record_on_error_safe else "continue"
        self.record_failure = {"t": t, "reason": reason, "policy": policy}
        if self.record_on_error_safe:
            self._safe()
            first = not self.sup.faulted
            self.sup.latch(t, "record_failed", error=reason)
            log.error("recording failed at t=%.4f s: %s; record.on_error=safe: outputs to the safe value, "
                      "ending the run (fault record_failed%s)", t, reason, "" if first else ", already faulted")
            self.request_stop("record_failed")
        else:
            log.error("recording failed at t=%.4f s: %s; record.on_error=continue: still controlling, "
                      "the rows from here on are not recorded (counted as lost)", t, reason)

    def _record_stop(self, write_us=0.0):
        """After the last cycle and the final safe write: one more row showing that write
        (u = 0, u_P = u_N = the safe value, the load's reference 0 N, flags
        ``FLAG_SAFE_STOP | FLAG_STALE``). No new
        sample was read: the last cycle's sample is repeated (its seq, as any stale row), the
        controller's last state; ``compute_us`` = the safe write's duration, ``wakeup_us`` 0;
        the last cycle's time (the write follows that cycle within its period). Not a control
        cycle: ``cycles`` does not count it, the record's ``rows`` do. Only for recorders that
        ask for it (``stop_row = True``: the MCAP log; not the in-memory table of ``simulate``)."""
        if self.sink is None or self._last_t < 0.0 or not getattr(self.rec, "stop_row", False):
            return
        ctl, m = self.ctl, self._last_m
        nan = math.nan
        if m is None:
            m_seq, y, y_true, pP, pN, f_ext = -1, nan, nan, nan, nan, nan
        else:
            m_seq, y, y_true, pP, pN, f_ext = m.seq, m.position, m.true_position, m.p_P, m.p_N, m.load_force
        flags = F.FLAG_SAFE_STOP | F.FLAG_STALE | (F.FLAG_FAULTED if self.sup.faulted else 0)
        safe = self.safe_v
        self.sink.put(self._last_t, m_seq, y, y_true, ctl.y_ref, ctl.sigma, ctl.sigma_dot, ctl.sigma_ddot,
                      ctl.v_hat, pP, pN, 0.0, safe, safe, ctl.u_n, ctl.u_d, ctl.delta_hat, ctl.sigma_star, flags,
                      write_us, 0.0, 0.0 if self.load_on else nan, f_ext)
        self.stop_rows += 1

    def _sync(self):
        """Let the bench drop what queued up during arming and deliver a fresh sample."""
        sync = getattr(self.hal, "sync", None)
        if sync is None:
            return
        try:
            if not sync(self.sync_timeout):
                log.warning("no fresh sample within %.3g s before the first cycle", self.sync_timeout)
        except Exception as exc:  # the first cycle's read reports the bench's state
            log.warning("bench sync before the first cycle failed: %s", exc)

    def _first_cycle(self, t):
        """Measure (and bound) the delay between the design and the first cycle."""
        delay = self.start_delay_s = time.monotonic() - self._armed_at
        if self.mode == "fast":
            return
        if delay > START_DELAY_WARN_S:
            log.warning("first cycle %.2f s after arming (prediction, recorder start, scheduling)", delay)
        if delay > START_DELAY_LIMIT_S and self.trigger == "timer":
            self._latch(t, "start_delay", delay_s=delay, limit_s=START_DELAY_LIMIT_S)

    def _fault_from(self, t, exc, kind_if_not_hal="backend_error"):
        """The one mapping from an exception to a fault: a HalError names its own kind."""
        if isinstance(exc, HalError):
            self._latch(t, exc.kind, error=str(exc))
        else:
            self._latch(t, kind_if_not_hal, error=f"{type(exc).__name__}: {exc}")

    def _safe(self):
        """Both outputs to the safe value (the backend's safe_state is idempotent)."""
        self.hal.safe_state()

    def _latch(self, t, kind, **detail):
        """Latch a fault the loop detected: safe outputs now, then log and record it."""
        first = not self.sup.faulted
        self._safe()
        if not first and kind == self._last_fault[0] and t - self._last_fault[1] < 1.0:
            # the same fault again while latched (e.g. a stale bus every cycle): count it, but
            # log and record it at most once a second - no string formatting per cycle, no growth
            self.repeated_faults += 1
            return
        self._last_fault = (kind, t)
        self.sup.latch(t, kind, **detail)
        self._report_fault(self.sup.faults[-1], first)

    def _latched_by_supervisor(self):
        self._safe()
        self._report_fault(self.sup.faults[-1], True)

    def _report_fault(self, f, first):
        t, kind, detail = f
        log.error("fault at t=%.4f s: %s %s%s", t, kind, detail, "" if first else " (already faulted)")
        if self.rec is not None:
            self.rec.record_fault(t, kind, detail)

    # --- results --------------------------------------------------------------
    def timing(self) -> dict:
        return {"mode": self.mode, "trigger": self.trigger, "rate_hz": 1.0 / self.period,
                "cycles": self.cycles, "overruns": self.overruns,
                "start_delay_s": self.start_delay_s if self.start_delay_s >= 0.0 else None,
                "max_overrun_streak": self.max_overrun_streak, "repeated_faults": self.repeated_faults,
                "compute_us": self.compute.summary(), "wakeup_latency_us": self.wakeup.summary(),
                "realtime": dict(self.rt.granted), "realtime_warnings": list(self.rt.warnings)}

    def fault_list(self) -> list:
        return [{"t": t, "kind": k, "detail": jsonable(d)}
                for t, k, d in self.sup.faults]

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

Segments (:mod:`epneu_rt.runtime.segment`): :meth:`Runtime.switch` (any thread) asks for
another controller, supervisor and recorder; :meth:`Runtime._boundary` swaps them in at the
top of the next cycle, before its read, so that a serving daemon's transitions lose no cycle.

Over 500 lines, for a reason: the loop, its boundary and its fault path are one compiled
class whose typed fields the cycle reads directly; split, the cycle would call across modules.
"""
from __future__ import annotations

import gc
import logging
import math
import threading
import time

import cython

from hal.base import HalError, Measurement

from ..errors import ControllerFault
from ..realtime import RealtimeSetup
from ..record import fields as F
from ..record.producer import sink_for
from .clocks import SimClock, TimerClock, TriggerClock
from .metrics import Histogram  # noqa: F401  (imported from here too)
from .segment import Segment, fault_list_of, timing_of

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

class Runtime:
    """Runs one experiment: arm, cycle until the duration ends or a signal, stop safely."""

    def __init__(self, cfg, backend, controller=None, recorder=None, notifier=None, *, segment=None):
        """``controller`` and ``recorder``: the run's one segment (a plain ``epneu-run``); or
        ``segment``, the first of a loop that switches (:meth:`switch`)."""
        self.cfg = cfg
        self.hal = backend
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
        self.overruns = 0               # from the clock, after run()
        self.max_overrun_streak = 0
        self.clock = None
        self.sync_timeout = max(1.0, lc["trigger_timeout_s"])   # s, for a fresh sample before the first cycle
        self.progress = None            # called with the cycle index every progress_every cycles
        self.progress_every = 1000
        self._stop = False
        self.loop_wall_s = 0.0          # wall time of the last run()'s cycles
        self.rt = RealtimeSetup.from_loop_section(lc)
        # recording failures (issue 13): looked for every RECORD_CHECK_S of loop time
        self.rec_check_every = max(1, int(round(RECORD_CHECK_S / self.period)))
        # the segments (runtime/segment.py): switch() asks, the top of the next cycle swaps
        self._switch_lock = threading.Lock()
        self._next = None               # the segment switch() asked for, until the boundary
        self._next_clears = False       # ... may begin although the current one is faulted (a reset)
        self._seg_end = False           # the current segment ends: its then at the next boundary
        self.cycles_before = 0          # cycles of the segments that ended
        self.k_last = -1                # the loop's index of the last cycle (-1: none ran)
        self.transitions = []           # (from kind, to kind, deadlines missed between), the last 1000
        self.n_transitions = 0
        self._overruns_base = 0         # the clock's overruns when the segment began
        self._seg_perf0 = 0.0
        if segment is None:
            segment = Segment("run", cfg, controller, recorder)
        self.seg = None
        self._install(segment, 0)

    def _install(self, seg, k):
        """The segment's parts and fresh counters into the fields the cycle uses (the cycle
        reads them as its own: no indirection per cycle). ``k``: its first cycle's index."""
        self.seg = seg
        self.ctl = seg.ctl
        self.rec = seg.rec
        self.sink = sink_for(seg.rec)   # where the loop puts each row: the recorder's
        self.sup = seg.sup
        self.stats = seg.stats          # tracking figures in constant memory (true position where known)
        self.compute, self.wakeup = seg.compute, seg.wakeup
        self.exit_on_fault = seg.exit_on_fault
        self.record_on_error_safe = seg.record_on_error_safe
        # the perturbation actuator (load.enabled): the segment's force reference F_ext,ref(t)
        # from its t = 0 (an experiment's), written with the valves' commands; 0 N when safe
        self.load_on, self.load_ref = seg.load_on, seg.load_ref
        self.design, self.m0 = seg.design, seg.m0
        self._armed_at = seg.armed_at if seg.armed_at is not None else time.monotonic()
        self.k0 = k
        self.hal_t0 = k * self.period   # the backend's time at the segment's t = 0
        self.k_end = k + seg.n_max if seg.n_max >= 0 else -1   # its duration's end (the loop's index)
        self.cycles = 0
        self.start_delay_s = -1.0       # design -> first cycle, s (-1: no cycle ran)
        self.stop_reason = None
        self._seg_end = False
        self._last_seq = None           # seq of the last sample (a repeat is flagged stale)
        self._last_fault = (None, -1e9)  # (kind, t) of the last fault logged
        self.repeated_faults = 0        # faults repeated while latched, counted but not logged
        self.record_failure = None      # {"t", "reason", "policy"} once the recording failed
        self._last_t = -1.0             # segment time of the last cycle (-1: none ran)
        self._last_m = None             # the last cycle's sample (repeated in the stop row)
        self.stop_rows = 0              # rows recorded after the last cycle (the safe write)

    # --- control of the run ---------------------------------------------------
    def request_stop(self, reason: str = "signal") -> None:
        """Stop after the current cycle (epneu_rt.runtime.signals.StopRequest calls it): the run
        ends, and with it the segment it runs (``reason`` its stop reason)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop = True

    def end_segment(self, reason: str, segment=None) -> bool:
        """The current segment (if it is ``segment``, when given) ends after this cycle: the
        loop goes on with the segment :meth:`switch` asked for, else with its ``then``; with
        neither, the run ends (:meth:`request_stop`). Any thread. False: ``segment`` is not
        the one running (not begun yet, or ended already)."""
        with self._switch_lock:
            if segment is not None and segment is not self.seg:
                return False
            if self.stop_reason is None:
                self.stop_reason = reason
            if self._next is None and self.seg.then is None:
                self._stop = True
            else:
                self._seg_end = True
            return True

    def switch(self, segment, clears_fault: bool = False) -> bool:
        """Run ``segment`` from the next cycle boundary on (any thread; the loop applies it at
        the top of its next cycle, before the read): the current segment drives the safe value,
        records its stop row and ends (stop reason ``switch``). A faulted segment is left only
        for a segment that ``clears_fault`` (a reset) or for its own ``then``: another switch is
        refused at the boundary (``segment.refused`` says why, ``started`` and ``ended`` are
        set). False: a switch is pending already, or the run has ended."""
        with self._switch_lock:
            if self._next is not None or self._stop:
                return False
            self._next_clears = clears_fault
            self._next = segment
            return True

    # --- what other threads may read while the loop runs --------------------------------
    def last_sample(self):
        """The last cycle's sample (hal.base.Measurement), or None before the first."""
        return self._last_m

    def total_cycles(self) -> int:
        """Cycles of every segment so far."""
        return self.cycles_before + self.cycles

    def segment_overruns(self) -> int:
        """Deadlines of the current segment that ran no cycle, so far."""
        return 0 if self.clock is None else self.clock.overruns - self._overruns_base

    def loop_time(self) -> float:
        """The backend's time (s) of the next cycle: the loop's index times the period."""
        return 0.0 if self.clock is None else self.clock.k * self.period

    def cycles_of(self, segment) -> int:
        """A segment's cycles: counted live while it runs, its result once it ended."""
        return self.cycles if segment is self.seg else segment.cycles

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

    def run(self, until_stopped: bool = False, other_threads: bool = False) -> None:
        """Cycle until ``loop.duration`` ends or :meth:`request_stop`; ``until_stopped``: until
        :meth:`request_stop` only (a serving daemon, whose segments switch within the run).
        ``other_threads``: the process has Python threads that must run while the loop sleeps
        (the timer sleeps without the GIL)."""
        fast = self.mode == "fast"
        n_max = int(round(self.duration / self.period)) if self.duration > 0 and not until_stopped else None
        clock = self.clock = self.make_clock(n_max)
        if other_threads and isinstance(clock, TimerClock):
            clock.release_gil = True
        if not fast:
            self.rt.apply()
            self._sync()
        gc.collect()
        gc.disable()  # no collector pauses inside the loop; the cycle allocates no reference cycles
        t_start = self._seg_perf0 = time.perf_counter()
        try:
            self._loop(clock)
        finally:
            t_end = time.perf_counter()
            self.loop_wall_s = t_end - t_start   # the cycles only, not the set-up
            self.overruns = clock.overruns - self._overruns_base
            self.max_overrun_streak = clock.max_streak
            gc.enable()
            t_safe = time.perf_counter()
            self._safe()
            self._record_stop((time.perf_counter() - t_safe) * 1e6)
            if not fast:
                self.rt.undo()
            self._store(self.seg, self.overruns, t_end, "duration")
            self.seg.ended.set()
            with self._switch_lock:
                pending, self._next = self._next, None
                self._stop = True           # no switch() after the run
            if pending is not None:         # asked for, never begun
                pending.refused = "the run ended"
                pending.stop_reason = self.stop_reason
                pending.started.set()
                pending.ended.set()
        if self.stop_reason is None:
            self.stop_reason = "duration"

    def _store(self, seg, overruns, t_end, reason):
        """The segment that ends: its results from the loop's counters (Segment's docstring)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        seg.rec = self.rec              # a recorder may be given after the Runtime was made
        seg.design, seg.m0 = self.design, self.m0
        seg.cycles = self.cycles
        seg.overruns = overruns
        seg.max_overrun_streak = self.clock.max_streak
        seg.repeated_faults = self.repeated_faults
        seg.start_delay_s = self.start_delay_s
        seg.stop_reason = self.stop_reason
        seg.record_failure = self.record_failure
        seg.stop_rows = self.stop_rows
        seg.loop_wall_s = t_end - self._seg_perf0
        seg.realtime, seg.realtime_warnings = dict(self.rt.granted), list(self.rt.warnings)

    def _boundary(self, k):
        """The top of cycle k, before its read: the current segment ends (a :meth:`switch`, its
        :meth:`end_segment`, its duration) and the next begins with this cycle. The one that
        ends drives the safe value and records its stop row; a fault it ends with is carried
        into its ``then`` (detail ``{kind: name}`` added), which starts faulted. False: nothing
        comes after it, the run ends."""
        p0 = time.perf_counter()
        clock = self.clock
        with self._switch_lock:
            old = self.seg
            nxt = self._next
            by_duration = self.k_end >= 0 and k >= self.k_end
            ends = self._seg_end or by_duration
            if nxt is not None and self.sup.faulted and not self._next_clears and nxt is not old.then:
                self._next = None           # an experiment does not start from a faulted segment
                nxt.refused = f"the {old.kind} segment is faulted"
                nxt.started.set()
                nxt.ended.set()
                nxt = None
            if nxt is None:
                nxt = old.then if ends else None
                if nxt is None:
                    if ends:
                        self.request_stop("duration")
                    return not ends
            self._next = None
            e = self.k_end if by_duration else k       # the old segment's deadlines end here
            after_end = k - e if k > e else 0           # ... those after it are the next one's
            if self.stop_reason is None:
                self.stop_reason = "duration" if by_duration else "switch"
            t_safe = time.perf_counter()
            self._safe()
            self._record_stop((time.perf_counter() - t_safe) * 1e6)
            base = clock.overruns - after_end
            self._store(old, base - self._overruns_base, p0, self.stop_reason)
            self.cycles_before += self.cycles
            missed = k - self.k_last - 1 if self.k_last >= 0 else 0
            if old.sup.faulted and nxt is old.then:
                t_f, kind, detail = old.sup.fault
                nxt.sup.latch(t_f, kind, **dict(detail, **{old.kind: old.name}))
            self._install(nxt, k)
            self._overruns_base = base
            clock.max_streak = clock.streak
            self._seg_perf0 = p0
            nxt.missed_before = missed
            self.transitions.append((old.kind, nxt.kind, missed))
            self.n_transitions += 1
            if len(self.transitions) > 2000:
                del self.transitions[:-1000]
        old.ended.set()
        nxt.switch_us = (time.perf_counter() - p0) * 1e6
        return True

    def _loop(self, clock):
        """The one loop: the clock says when (and how) cycle k runs; the cycle does the rest."""
        period = self.period
        perf = time.perf_counter
        sup = self.sup
        check_every = self.rec_check_every
        check_in = check_every
        # where the rows go (the recorder's sink: given after the Runtime was made, in a plain
        # run), and the watchdog's ping or None where there is none (fixed with the notifier)
        self.sink = sink_for(self.rec)
        nt = self.notifier
        self._watchdog = nt.watchdog if nt is not None and getattr(nt, "watchdog_enabled", True) else None
        clock.start()
        while not self._stop:
            k = clock.next()
            if k < 0:
                break
            if self._next is not None or self._seg_end or (self.k_end >= 0 and k >= self.k_end):
                if not self._boundary(k):   # the segment ended, none after it: the run ends
                    break
                sup = self.sup
            t0 = perf()
            t = (k - self.k0) * period      # the segment's time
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
            self._cycle(t, k - self.k0, t0, clock.late_s * 1e6, flags)
            self._last_t = t
            self.k_last = k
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
        th = t + self.hal_t0            # the backend's time: continuous across segments
        u = 0.0
        m = None
        f_ref = self.load_ref.force(t) if self.load_on else math.nan   # N, beside the position reference
        try:
            got = hal.read(th)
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
            hal.write(u_P, u_N, th, f_cmd)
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
            hal.after_cycle(th)
        except Exception as exc:
            if not sup.faulted:
                self._fault_from(t, exc)
        if sup.faulted and self.exit_on_fault:
            self.end_segment("fault")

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
            self.end_segment("record_failed")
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
        if self.sink is None or self._last_t < 0.0 or not getattr(self.rec, "stop_row", False) or not self.seg.stop_row:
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
        self.seg.k0 = self.k0
        self.seg.started.set()
        if self.mode == "fast":
            return
        if delay > START_DELAY_WARN_S:
            log.warning("first cycle %.2f s after arming (prediction, recorder start, scheduling)", delay)
        if delay > START_DELAY_LIMIT_S and self.trigger == "timer":
            self._latch(t, "start_delay", delay_s=delay, limit_s=START_DELAY_LIMIT_S)

    def _fault_from(self, t, exc, kind_if_not_hal="backend_error"):
        """The one mapping from an exception to a fault: a HalError, or a controller's own limit
        (ControllerFault: the calibration's), names its own kind."""
        if isinstance(exc, (HalError, ControllerFault)):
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
        return timing_of(self, self.rt.granted, self.rt.warnings)

    def fault_list(self) -> list:
        return fault_list_of(self.sup)

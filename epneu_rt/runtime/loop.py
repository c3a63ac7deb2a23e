"""The 1 kHz control loop.

One cycle, top to bottom in :meth:`Runtime._cycle`::

    wait for the deadline (or the sensor frame) -> read -> supervise -> estimate+control
    -> saturate -> write -> record -> watchdog -> backend's after-cycle work

Timing: absolute deadlines t_k = t_start + k/rate on CLOCK_MONOTONIC
(``time.sleep`` is clock_nanosleep on the monotonic clock in CPython >= 3.11),
an optional busy-wait tail before each deadline (``loop.busy_wait_us``).
Wake-up latency = wake time - deadline; compute time = read start -> write
end. A wake-up later than a whole period counts the missed deadlines as
overruns and skips them (the loop never runs cycles back to back to catch up);
under ``loop.overrun_policy: fault`` a streak of ``loop.overrun_fault_streak``
missed cycles latches a fault.

Modes: ``realtime`` (wall clock; SCHED_FIFO, mlockall and CPU affinity when
permitted, warning when not) and ``fast`` (simulated time, sim backend only:
no sleeping, the backend's plant advances one period per cycle).

The hot path does no file I/O and no string formatting: the recorder takes a
tuple (its writer runs elsewhere), timing goes into fixed histograms, faults
are formatted only when they happen.
"""
from __future__ import annotations

import gc
import logging
import math
import signal
import time

from hal.base import HalError, Measurement

from ..realtime import RealtimeSetup
from ..record import fields as F
from .metrics import OnlineStats
from .supervisor import Supervisor

log = logging.getLogger("epneu_rt.runtime.loop")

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
        self.notifier = notifier
        lc = cfg["loop"]
        self.mode = lc["mode"]
        self.period = 1.0 / lc["rate_hz"]
        self.duration = lc["duration"]
        self.trigger = lc["trigger"]
        self.busy_wait = lc["busy_wait_us"] * 1e-6
        self.overrun_fault = lc["overrun_policy"] == "fault"
        self.overrun_streak_limit = lc["overrun_fault_streak"]
        self.safe_v = cfg["safety"]["safe_voltage"]
        self.exit_on_fault = cfg["safety"]["on_fault"] == "exit"
        self.sup = Supervisor(cfg)
        self.compute = Histogram()
        self.wakeup = Histogram()
        self.cycles = 0
        self.overruns = 0
        self.max_overrun_streak = 0
        self.stop_reason = None
        self._stop = False
        self.design = None
        self.m0 = None
        self.loop_wall_s = 0.0          # wall time of the last run()'s cycles
        self._last_seq = None           # seq of the last sample (a repeat is flagged stale)
        self._last_fault = (None, -1e9)  # (kind, t) of the last fault logged
        self.repeated_faults = 0        # faults repeated while latched, counted but not logged
        self.rt = RealtimeSetup.from_loop_section(lc)
        # tracking figures in constant memory (true position where the backend knows it)
        self.stats = OnlineStats(controller.tf, self.period, cfg["limits"]["u_max"])

    # --- control of the run ---------------------------------------------------
    def request_stop(self, reason: str = "signal") -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop = True

    def install_signal_handlers(self):
        def handler(signum, frame):
            self.request_stop(signal.Signals(signum).name)
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, handler)

    def arm(self) -> dict:
        """Open the bench, read x(0), design the nominal trajectory. Outputs stay safe."""
        self.hal.open()
        self.hal.safe_state()
        m0 = self.hal.read(0.0)
        self.m0 = m0
        self.design = self.ctl.arm(0.0, m0)
        return self.design

    # --- the loop ---------------------------------------------------------------
    def run(self) -> None:
        fast = self.mode == "fast"
        n_max = int(round(self.duration / self.period)) if self.duration > 0 else None
        if not fast:
            self.rt.apply()
        gc.collect()
        gc.disable()  # no collector pauses inside the loop; the cycle allocates no reference cycles
        t_start = time.perf_counter()
        try:
            if fast:
                self._run_fast(n_max)
            elif self.trigger == "sensor_frame":
                self._run_triggered(n_max)
            else:
                self._run_timer(n_max)
        finally:
            self.loop_wall_s = time.perf_counter() - t_start   # the cycles only, not the set-up
            gc.enable()
            self.hal.safe_state()
            if not fast:
                self.rt.undo()
        if self.stop_reason is None:
            self.stop_reason = "duration"

    def _run_fast(self, n_max):
        period = self.period
        perf = time.perf_counter
        k = 0
        while not self._stop and (n_max is None or k < n_max):
            t0 = perf()
            self._cycle(k * period, k, t0, 0.0)
            k += 1

    def _run_timer(self, n_max):
        period = self.period
        clock = time.monotonic
        perf = time.perf_counter
        busy = self.busy_wait
        start = clock() + 2 * period
        k = 0
        streak = 0
        while not self._stop and (n_max is None or k < n_max):
            deadline = start + k * period
            now = clock()
            if deadline - now > busy:
                time.sleep(deadline - now - busy)
            while clock() < deadline:
                pass
            woke = clock()
            t0 = perf()
            late = woke - deadline
            if late >= period:
                missed = int(late / period)
                if n_max is not None and k + missed >= n_max:
                    missed = n_max - k   # the run's time is up: count what was missed, stop
                    self.overruns += missed
                    break
                self.overruns += missed
                streak += missed
                k += missed
                if streak > self.max_overrun_streak:
                    self.max_overrun_streak = streak
                if self.overrun_fault and streak >= self.overrun_streak_limit and not self.sup.faulted:
                    self._fault(k * period, "overrun", missed_cycles=streak, late_s=late)
            else:
                streak = 0
            self._cycle(k * period, k, t0, late * 1e6, F.FLAG_OVERRUN if streak else 0)
            k += 1

    def _run_triggered(self, n_max):
        """One cycle per received sensor frame (lockstep with the sensor node / emulator)."""
        period = self.period
        perf = time.perf_counter
        k = 0
        timeout = self.cfg["loop"]["trigger_timeout_s"]
        while not self._stop and (n_max is None or k < n_max):
            try:
                got = self.hal.wait_for_sample(timeout)
            except HalError as exc:
                self._fault(k * period, exc.kind, error=str(exc))
                got = False
            if not got:
                if not self.sup.faulted:
                    self._fault(k * period, "sensor_stale", waited_s=timeout)
                # a cycle without a new sample: writes the safe value and logs the event
                self._cycle(k * period, k, perf(), 0.0, F.FLAG_STALE)
                if self.exit_on_fault:
                    break
                # no frames, no cycles: let the waited time count towards the run's duration
                k += max(1, int(round(timeout / period)))
                continue
            self._cycle(k * period, k, perf(), 0.0)
            k += 1

    def _cycle(self, t, k, t0, wake_us, flags=0):
        """read -> supervise -> control -> saturate -> write -> record. Never raises."""
        hal, ctl, sup = self.hal, self.ctl, self.sup
        safe = self.safe_v
        u = 0.0
        try:
            m = hal.read(t)
            if not isinstance(m, Measurement):  # the contract; the compiled stages take nothing else
                raise TypeError(f"read() returned {type(m).__name__}, not hal.base.Measurement")
        except HalError as exc:
            m = None
            self._fault(t, exc.kind, error=str(exc))
        except Exception as exc:  # a backend bug must not take the daemon down with valves open
            m = None
            self._fault(t, "backend_error", error=f"{type(exc).__name__}: {exc}")
        if not sup.faulted and m is not None and sup.check_measurement(t, m) is not None:
            self._on_new_fault()
        if not sup.faulted:
            try:
                u = ctl.step(t, m)
            except Exception as exc:  # a bug or a math domain error must not leave the valves open
                self._fault(t, "internal_error", error=f"{type(exc).__name__}: {exc}")
            else:
                if sup.check_control(t, ctl, u) is not None:
                    self._on_new_fault()
        if sup.faulted:
            u_P = u_N = safe
            u = 0.0
            ctl.applied(0.0)
            flags |= F.FLAG_FAULTED
        else:
            u_P, u_N = u, -u
        try:
            hal.write(u_P, u_N, t)
        except Exception as exc:
            kind = exc.kind if isinstance(exc, HalError) else "backend_error"
            self._fault(t, kind, error=f"{type(exc).__name__}: {exc}")
            hal.safe_state()
        compute_us = (time.perf_counter() - t0) * 1e6
        self.compute.add(compute_us)
        self.wakeup.add(wake_us)
        self.cycles += 1
        if ctl.saturated:
            flags |= F.FLAG_SATURATED
        if ctl.after_tf:
            flags |= F.FLAG_AFTER_TF
        if m is None:
            m_seq, y, y_true, pP, pN = -1, math.nan, math.nan, math.nan, math.nan
        else:
            m_seq, y, y_true, pP, pN = m.seq, m.position, m.true_position, m.p_P, m.p_N
            if self._last_seq == m_seq:
                flags |= F.FLAG_STALE
            self._last_seq = m_seq
        self.stats.add(k, t, (y_true if y_true == y_true else y) - ctl.y_ref, u)
        if self.rec is not None:
            self.rec.record((t, m_seq, y, y_true, ctl.y_ref, ctl.sigma, ctl.sigma_dot, ctl.sigma_ddot,
                             ctl.v_hat, pP, pN, u, u_P, u_N, ctl.u_n, ctl.u_d, ctl.delta_hat,
                             ctl.sigma_star, flags, compute_us, wake_us))
        if self.notifier is not None and not (flags & F.FLAG_OVERRUN):
            self.notifier.watchdog()
        try:
            hal.after_cycle(t)
        except Exception as exc:
            if not sup.faulted:
                kind = exc.kind if isinstance(exc, HalError) else "backend_error"
                self._fault(t, kind, error=f"{type(exc).__name__}: {exc}")
        if sup.faulted and self.exit_on_fault:
            self.request_stop("fault")

    def _fault(self, t, kind, **detail):
        first = not self.sup.faulted
        self.hal.safe_state()
        if not first and kind == self._last_fault[0] and t - self._last_fault[1] < 1.0:
            # the same fault again while latched (e.g. a stale bus every cycle): count it, but
            # log and record it at most once a second - no string formatting per cycle, no growth
            self.repeated_faults += 1
            return
        self._last_fault = (kind, t)
        self.sup.latch(t, kind, **detail)
        self._report_fault(self.sup.faults[-1], first)

    def _on_new_fault(self):
        self.hal.safe_state()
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
                "max_overrun_streak": self.max_overrun_streak, "repeated_faults": self.repeated_faults,
                "compute_us": self.compute.summary(), "wakeup_latency_us": self.wakeup.summary(),
                "realtime": dict(self.rt.granted), "realtime_warnings": list(self.rt.warnings)}

    def fault_list(self) -> list:
        return [{"t": t, "kind": k, "detail": {a: _jsonable(b) for a, b in d.items()}}
                for t, k, d in self.sup.faults]


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v

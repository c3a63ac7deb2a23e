"""When the next cycle runs: the loop's clock as a policy object (ros2_control's sleep policy).

The loop (:class:`epneu_rt.runtime.loop.Runtime`) is one body for every clock::

    clock.start()
    while (k := clock.next()) >= 0:     # blocks until cycle k is due
        ... one cycle at t = k * period ...

After ``next()`` the clock tells how the cycle came about: ``late_s`` (wake-up latency:
wake time - deadline; 0 where there is no deadline), ``missed`` (deadlines skipped just
before this cycle: overruns), ``streak`` (consecutive missed deadlines up to this cycle),
``fresh`` (False when the cycle runs without a new sample: a trigger timeout) and ``error``
(a HAL error raised while waiting, or None). ``next()`` returns -1 when the run's duration
(``n_max`` cycles, None = unlimited) is used up, skipped cycles included.

* :class:`SimClock` - simulated time (``loop.mode: fast``): every cycle is due at once;
  ``stalls`` (cycle index, cycles) inject a stall of the loop in simulated time: those
  cycles are skipped as a late wake-up skips them in real time (``sim.faults`` kind
  ``stall`` in fast mode), so a stall's effect on the control is reproducible.
* :class:`TimerClock` - absolute deadlines t_k = t_start + k * period on CLOCK_MONOTONIC,
  an optional busy-wait tail (``loop.busy_wait_us``). A wake-up a whole period late or more
  skips the missed deadlines (counted in ``overruns``; the loop never runs cycles back to
  back to catch up). The compiled build sleeps with ``clock_nanosleep(CLOCK_MONOTONIC,
  TIMER_ABSTIME)`` to the deadline itself, holding the GIL (a plain run's loop process has no
  other Python thread), which leaves out the interpreter's sleep/return path and its rounding
  of a relative timeout; the pure source uses ``time.sleep``. ``release_gil``: sleep without
  the GIL, for a process whose other threads must run meanwhile (a serving daemon's control
  socket: holding the GIL through the sleep left them only the moments the cycle ran bytecode,
  and a flood of requests was answered in seconds).
* :class:`TriggerClock` - one cycle per new sample (``loop.trigger: sensor_frame``): waits
  on the backend's ``wait_for_sample(timeout)``; a timeout is a cycle without a fresh sample
  (the loop writes the safe value), and the waited time counts towards the duration.
"""
from __future__ import annotations

import time

import cython

if cython.compiled:
    from cython.cimports.epneu_rt.runtime._ctime import sleep_until_monotonic
else:
    sleep_until_monotonic = None

_monotonic = time.monotonic


class SimClock:
    """Simulated time: no waiting. ``stalls``: [(k, n)], skip n cycles before cycle k."""

    def __init__(self, n_max=None, stalls=()):
        self.n_max = -1 if n_max is None else int(n_max)
        self.stalls = sorted((int(k), int(n)) for k, n in stalls if n > 0)
        self.k = 0
        self.late_s = 0.0
        self.missed = 0
        self.streak = 0
        self.overruns = 0
        self.max_streak = 0
        self.fresh = True
        self.error = None

    def start(self) -> None:
        self.k = 0
        self._pending = list(self.stalls)

    def next(self):
        k = self.k
        if self.n_max >= 0 and k >= self.n_max:
            return -1
        missed = self._pending.pop(0)[1] if self._pending and k >= self._pending[0][0] else 0
        return self._after(k, missed)

    def _after(self, k, missed):
        """Cycle k is due after ``missed`` skipped deadlines: count them (overruns, the streak)
        and return the index of the cycle to run, or -1 when the run's time is used up."""
        self.missed = 0
        if missed <= 0:
            self.streak = 0
            self.k = k + 1
            return k
        if self.n_max >= 0 and k + missed >= self.n_max:
            self.overruns += self.n_max - k   # the run's time is up: count what was missed, stop
            self.k = self.n_max
            return -1
        self.missed = missed
        self.overruns += missed
        self.streak += missed
        if self.streak > self.max_streak:
            self.max_streak = self.streak
        k += missed
        self.k = k + 1
        return k


class TimerClock(SimClock):
    """Absolute deadlines on the monotonic clock. ``period`` and ``busy_wait`` in seconds."""

    def __init__(self, period: float, n_max=None, busy_wait: float = 0.0):
        SimClock.__init__(self, n_max)
        self._pending = []
        self.period = float(period)
        self.busy_wait = float(busy_wait)
        self.t_start = 0.0
        self.release_gil = False

    def start(self) -> None:
        self.k = 0
        self.streak = 0
        self.t_start = _monotonic() + 2.0 * self.period   # the first deadline: time to settle

    def next(self):
        k = self.k
        n_max = self.n_max
        if n_max >= 0 and k >= n_max:
            return -1
        period = self.period
        deadline = self.t_start + k * period
        wake_at = deadline - self.busy_wait
        now = _monotonic()
        if wake_at > now:
            if cython.compiled:
                if self.release_gil:
                    with cython.nogil:
                        sleep_until_monotonic(wake_at)
                else:
                    sleep_until_monotonic(wake_at)
            else:
                time.sleep(wake_at - now)
        while _monotonic() < deadline:   # the busy-wait tail (and sleep's early return)
            pass
        late = _monotonic() - deadline
        self.late_s = late
        return self._after(k, int(late / period) if late >= period else 0)


class TriggerClock(SimClock):
    """One cycle per sample from ``backend.wait_for_sample(timeout)``."""

    def __init__(self, backend, period: float, timeout: float, n_max=None):
        SimClock.__init__(self, n_max)
        self._pending = []
        self.backend = backend
        self.period = float(period)
        self.timeout = float(timeout)
        # a timeout lets the waited time count towards the run's duration
        self.skip = max(1, int(round(self.timeout / self.period)))

    def next(self):
        k = self.k
        if self.n_max >= 0 and k >= self.n_max:
            return -1
        self.error = None
        try:
            got = self.backend.wait_for_sample(self.timeout)
        except Exception as exc:   # the loop maps it to a fault (one place: Runtime._fault_from)
            self.error = exc
            got = False
        self.fresh = bool(got)
        self.k = k + (1 if got else self.skip)
        return k

"""Sample bookkeeping of a sensor stream with an 8-bit rolling counter: no bus, no clock.

The CAN backend (:mod:`hal.socketcan`) feeds every well-formed sensor frame to a
:class:`SampleTracker` and asks it for the sample to hand to the loop; the tracker
decides what is a new sample, a retransmission or a gap, and how old the newest one is.
Times are passed in (the frame's receive timestamp, the wall clock at read time, the
loop's ``now``), so the class is tested alone (tests/test_hal_samples.py).

Rules, with the counters they keep:

* **seq**: the counter unwrapped: the first sample is seq 1, then seq advances by the
  counter difference modulo 256 (255 -> 0 is +1), so lost samples show as a jump in seq.
* **exact repeat** (same counter, same payload): a retransmission, not a new sample;
  ``duplicate_samples``; refreshes the newest sample's receive time.
* **changed repeat** (same counter, another payload): taken as the next sample (+1);
  ``counter_jumps``, reported as a bad frame.
* **jump** (difference > 1): the sample is used; ``counter_jumps``, ``lost_samples`` +=
  difference - 1, reported as a bad frame.
* **age** of the newest sample at read time = wall clock - its receive time (never
  negative); older than ``stale_after_s``: stale, not handed over; ``stale_reads``;
  ``max_age_ms`` is the largest age handed over.
* **Measurement.t**: ``now - age`` at the first sample handed over, then ``period`` per
  seq (exact sample spacing: rates computed from it do not pick up the host's jitter).

Limits: a gap of 256 samples or a multiple of it is indistinguishable from no gap (the
counter has 8 bits); a gap is a jump of less than 256.
"""
from __future__ import annotations


class SampleTracker:
    """State of one sensor stream. ``period``: the sensor node's sample period (s);
    ``stale_after_s``: the largest age (s) at which a sample is still handed over."""

    def __init__(self, period: float, stale_after_s: float):
        self.period = float(period)
        self.stale_after_s = float(stale_after_s)
        self.reset()

    def reset(self) -> None:
        """Back to "no sample yet", counters at zero."""
        self.latest = None          # decoded values of the newest sample (counter last), None before any
        self.latest_data = b""      # its payload (to tell a retransmission from a changed repeat)
        self.latest_ts = 0.0        # its receive time (s, wall clock)
        self.latest_counter = 0     # its raw 8-bit counter
        self.seq = 0                # unwrapped sequence of the newest sample
        self.read_seq = 0           # seq last handed over by take()
        self.read_counter = 0       # raw counter of the sample last handed over (commands echo it)
        self.t_anchor = None        # Measurement.t of the first sample handed over
        self.seq_anchor = 0
        self.last_age = 0.0         # age (s) at the last take()
        self.duplicate_samples = 0
        self.counter_jumps = 0
        self.lost_samples = 0
        self.stale_reads = 0
        self.max_age_ms = 0.0

    # --- receive side ------------------------------------------------------------
    def add(self, values: tuple, data: bytes, ts: float, counter: int) -> tuple[bool, str | None]:
        """Account for one sensor frame: ``values`` decoded, ``data`` its payload, ``ts`` its
        receive time (s), ``counter`` its 8-bit counter. Returns (new sample?, problem): the
        problem, if any, is a bad frame to report (a jump or a changed repeat)."""
        problem = None
        if self.latest is not None:
            d = (counter - self.latest_counter) & 0xFF
            if d == 0:
                if data == self.latest_data:
                    self.duplicate_samples += 1
                    self.latest_ts = ts
                    return False, None
                self.counter_jumps += 1
                problem = f"sensor counter repeated ({counter}) with a different payload"
                d = 1
            elif d != 1:
                self.counter_jumps += 1
                self.lost_samples += d - 1
                problem = f"sensor counter jumped {self.latest_counter} -> {counter}"
            self.seq += d
        else:
            self.seq += 1
        self.latest = values
        self.latest_data = data
        self.latest_ts = ts
        self.latest_counter = counter
        return True, problem

    @property
    def unread(self) -> bool:
        """A sample newer than the one last handed over is there."""
        return self.seq > self.read_seq

    # --- read side ---------------------------------------------------------------------
    def age(self, wall_now: float) -> float:
        """Age (s) of the newest sample at wall-clock time ``wall_now`` (0 if from the future)."""
        age = wall_now - self.latest_ts
        return age if age > 0.0 else 0.0

    def take(self, now: float, wall_now: float) -> float | None:
        """Hand over the newest sample at loop time ``now``: its ``Measurement.t``, or None if
        it is stale (counted; :attr:`last_age` says how old). Needs a sample (:attr:`latest`)."""
        age = self.last_age = self.age(wall_now)
        if age > self.stale_after_s:
            self.stale_reads += 1
            return None
        if age * 1e3 > self.max_age_ms:
            self.max_age_ms = age * 1e3
        if self.t_anchor is None:
            self.t_anchor = now - age
            self.seq_anchor = self.seq
        self.read_seq = self.seq
        self.read_counter = self.latest_counter
        return self.t_anchor + (self.seq - self.seq_anchor) * self.period

    def counts(self) -> dict:
        """The counters, by the names the backend's stats use."""
        return {"counter_jumps": self.counter_jumps, "lost_samples": self.lost_samples,
                "duplicate_samples": self.duplicate_samples, "stale_reads": self.stale_reads,
                "max_age_ms": self.max_age_ms}

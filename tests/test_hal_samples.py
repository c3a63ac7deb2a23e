"""hal.samples.SampleTracker alone: the CAN backend's sample bookkeeping with no bus and no clock
(times are passed in): first sample, counter wrap-around, retransmissions, gaps, staleness and
Measurement.t."""
from __future__ import annotations

import pytest

from hal.samples import SampleTracker

PERIOD = 1e-3


def frame(counter, position=0.01):
    """(values, payload, counter) as the backend hands them over: the payload differs with the values."""
    values = (position, 4.0e5, 3.0e5, counter)
    return values, bytes([counter]) + repr(position).encode(), counter


def feed(tr, counter, ts, position=0.01):
    values, data, c = frame(counter, position)
    return tr.add(values, data, ts, c)


def test_first_sample():
    tr = SampleTracker(PERIOD, stale_after_s=0.05)
    assert tr.latest is None and tr.seq == 0 and not tr.unread
    assert feed(tr, 200, ts=10.0) == (True, None)          # any counter may come first: no jump
    assert tr.seq == 1 and tr.unread and tr.latest[3] == 200
    assert tr.counts() == {"counter_jumps": 0, "lost_samples": 0, "duplicate_samples": 0, "stale_reads": 0,
                           "max_age_ms": 0.0}
    t = tr.take(now=5.0, wall_now=10.002)                  # 2 ms old at the first read
    assert t == pytest.approx(5.0 - 0.002) and tr.t_anchor == t
    assert not tr.unread and tr.read_seq == 1 and tr.read_counter == 200
    assert tr.max_age_ms == pytest.approx(2.0)


def test_counter_wraps_255_to_0_without_a_jump():
    tr = SampleTracker(PERIOD, stale_after_s=1.0)
    seqs = []
    for i in range(600):                                   # 250..255, 0..: two wraps and more
        assert feed(tr, (250 + i) & 0xFF, ts=float(i), position=i * 1e-6) == (True, None)
        seqs.append(tr.seq)
    assert seqs == list(range(1, 601))
    assert tr.counter_jumps == 0 and tr.lost_samples == 0


def test_exact_repeat_is_a_retransmission_and_refreshes_the_age():
    tr = SampleTracker(PERIOD, stale_after_s=0.05)
    values, data, c = frame(7)
    assert tr.add(values, data, 1.0, c) == (True, None)
    tr.take(0.0, 1.0)
    assert tr.add(values, data, 1.04, c) == (False, None)  # resent: the same sample
    assert tr.seq == 1 and not tr.unread and tr.duplicate_samples == 1 and tr.counter_jumps == 0
    assert tr.age(1.08) == pytest.approx(0.04)             # from the retransmission's time
    assert tr.take(0.08, 1.08) is not None                 # not stale thanks to it


def test_changed_repeat_is_the_next_sample_and_a_bad_frame():
    tr = SampleTracker(PERIOD, stale_after_s=1.0)
    feed(tr, 7, 1.0, position=0.03)
    new, problem = feed(tr, 7, 1.001, position=0.04)       # same counter, other payload
    assert new and tr.seq == 2 and tr.latest[0] == 0.04
    assert "repeated (7) with a different payload" in problem
    assert tr.counter_jumps == 1 and tr.lost_samples == 0 and tr.duplicate_samples == 0


@pytest.mark.parametrize("last, nxt, lost", [(0, 5, 4), (250, 3, 8), (255, 1, 1), (10, 9, 254)])
def test_gaps_advance_seq_by_the_counter_difference(last, nxt, lost):
    tr = SampleTracker(PERIOD, stale_after_s=1.0)
    feed(tr, last, 1.0)
    new, problem = feed(tr, nxt, 1.001)
    assert new and tr.seq == 1 + lost + 1
    assert problem == f"sensor counter jumped {last} -> {nxt}"
    assert tr.counter_jumps == 1 and tr.lost_samples == lost
    feed(tr, (nxt + 1) & 0xFF, 1.002)                     # back in step: no more jumps
    assert tr.counter_jumps == 1 and tr.seq == lost + 3


def test_stale_timing_from_frame_timestamps():
    tr = SampleTracker(PERIOD, stale_after_s=0.05)
    feed(tr, 0, ts=100.0)
    assert tr.take(0.0, 100.0) == pytest.approx(0.0)
    assert tr.take(0.05, 100.05) is not None               # exactly at the limit: still fresh
    assert tr.take(0.08, 100.08) is None                   # 80 ms old: stale, not handed over
    assert tr.stale_reads == 1 and tr.last_age == pytest.approx(0.08)
    assert tr.max_age_ms == pytest.approx(50.0)            # the largest age handed over
    assert tr.age(99.0) == 0.0                             # a frame "from the future": age 0
    feed(tr, 1, ts=100.085)
    feed(tr, 2, ts=100.09)
    t = tr.take(0.09, 100.09)                              # recovers with a fresh frame
    assert t == pytest.approx(tr.t_anchor + 2 * PERIOD)    # one period per seq from the anchor
    assert tr.read_seq == 3 and tr.read_counter == 2


def test_measurement_t_spacing_ignores_read_jitter():
    tr = SampleTracker(PERIOD, stale_after_s=1.0)
    ts = []
    for k in range(5):
        feed(tr, k, ts=k * PERIOD)
        ts.append(tr.take(now=k * PERIOD + 0.0003 * (k % 2), wall_now=k * PERIOD + 0.0003 * (k % 2)))
    assert ts == pytest.approx([k * PERIOD for k in range(5)], abs=1e-12)


def test_reset():
    tr = SampleTracker(PERIOD, stale_after_s=1.0)
    feed(tr, 3, 1.0)
    feed(tr, 9, 1.0)
    tr.take(0.0, 1.0)
    tr.reset()
    assert tr.latest is None and tr.seq == 0 and tr.t_anchor is None and tr.counter_jumps == 0
    assert feed(tr, 40, 2.0) == (True, None) and tr.seq == 1

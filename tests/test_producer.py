"""The loop's end of the recording (epneu_rt/record/producer.py) on a real shared-memory ring,
and the sim backend's world calls (hal/sim.py WorldBase) for a world that is not one."""
from __future__ import annotations

import math
import mmap
import struct

import pytest

from epneu_rt import config
from epneu_rt.record import recorder, ring
from epneu_rt.record.fields import FIELD_NAMES
from epneu_rt.record.producer import CycleSink, RingProducer, TupleSink, sink_for

N = len(FIELD_NAMES)
ROW = struct.Struct("<%dd" % N)


def make_ring(q: int) -> mmap.mmap:
    return mmap.mmap(-1, ring._SLOTS + q * ROW.size)


def row(i: int) -> tuple:
    r = [0.001 * i, i] + [math.sin(i + k) * 10.0 ** (k % 5 - 2) for k in range(N - 2)]
    r[FIELD_NAMES.index("flags")] = i % 64
    r[FIELD_NAMES.index("y_true")] = math.nan
    return tuple(r)


def slot(mm, q, i) -> tuple:
    return ROW.unpack_from(mm, ring._SLOTS + (i % q) * ROW.size)


def u64(mm, off) -> int:
    return struct.unpack_from("<Q", mm, off)[0]


def test_put_stores_the_row_in_its_slot_and_publishes_the_head():
    q = 4
    mm = make_ring(q)
    p = RingProducer(mm, q, N)
    assert isinstance(p, CycleSink)
    for i in range(3):
        p.put(*row(i))
        assert u64(mm, ring._HEAD) == i + 1 == p.head
    got = slot(mm, q, 1)
    want = row(1)
    assert got[:3] == want[:3] and math.isnan(got[3]) and got[4:] == want[4:]
    assert u64(mm, ring._T0SET) == 1 and struct.unpack_from("<q", mm, ring._T0)[0] > 0
    # the tuple form is the same call
    p.record(row(3))
    assert slot(mm, q, 3)[FIELD_NAMES.index("seq")] == 3.0 and p.head == 4


def test_a_full_ring_drops_and_counts_or_asks_on_full():
    q = 2
    mm = make_ring(q)
    p = RingProducer(mm, q, N)
    for i in range(5):
        p.put(*row(i))
    assert (p.head, p.dropped) == (2, 3)
    assert slot(mm, q, 0)[0] == 0.0 and slot(mm, q, 1)[0] == 0.001   # the first two stay
    # the writer took one: room again
    struct.pack_into("<Q", mm, ring._TAIL, 1)
    p.put(*row(5))
    assert (p.head, p.dropped) == (3, 3) and slot(mm, q, 2)[0] == pytest.approx(0.005)

    asked = []

    def on_full(head):          # stands in for the recorder's wait for the writer
        asked.append(head)
        struct.pack_into("<Q", mm, ring._TAIL, head)     # the writer emptied the ring
        return head

    p2 = RingProducer(make_ring(q), q, N, on_full)
    mm2 = p2.mm
    for i in range(4):
        p2.put(*row(i))
    assert asked == [2] and p2.dropped == 0 and p2.head == 4
    assert u64(mm2, ring._HEAD) == 4


def test_after_a_failure_rows_are_counted_lost_and_release_frees_the_ring():
    q = 4
    mm = make_ring(q)
    p = RingProducer(mm, q, N)
    p.put(*row(0))
    p.failed = True
    p.put(*row(1))
    p.put(*row(2))
    assert (p.head, p.lost, p.dropped) == (1, 2, 0) and u64(mm, ring._HEAD) == 1
    p.release()
    p.put(*row(3))               # after release: counted, nothing touched
    assert p.lost == 3
    mm.close()                   # no view of the ring is left


def test_the_producer_refuses_a_ring_of_another_row():
    with pytest.raises(ValueError, match="23 fields"):
        RingProducer(make_ring(2), 2, N + 1)


def test_tuple_sink_and_sink_for():
    class Rows:
        def __init__(self):
            self.rows = []

        def record(self, r):
            self.rows.append(r)

    target = Rows()
    s = sink_for(target)
    assert isinstance(s, TupleSink)
    r = row(7)
    s.put(*r)
    got = target.rows[0]
    assert len(got) == N and got[:3] == r[:3] and math.isnan(got[3]) and got[4:] == r[4:]
    assert isinstance(got[1], int) and isinstance(got[FIELD_NAMES.index("flags")], int)
    assert sink_for(None) is None

    class WithSink:
        sink = RingProducer(make_ring(2), 2, N)

    assert sink_for(WithSink()) is WithSink.sink


def test_a_recorder_hands_its_ring_producer_to_the_loop(tmp_path):
    rec = recorder.Recorder(str(tmp_path / "r.mcap"), metadata={"config": {"loop": {"rate_hz": 1000.0}}})
    assert rec.sink is None
    rec.start()
    try:
        assert isinstance(rec.sink, RingProducer) and sink_for(rec) is rec.sink
        for i in range(10):
            rec.sink.put(*row(i))
        rec.record(row(10))
    finally:
        st = rec.close()
    assert st["rows"] == st["written"] == 11 and st["dropped"] == st["lost"] == 0


# --- the sim backend over a world that is not a WorldBase --------------------------------------
def test_the_sim_backend_runs_a_plain_protocol_world_the_same(tmp_path):
    from hal.sim import ProtocolWorld, SimBackend, WorldBase, as_world_base
    from epneu_rt.sim.world import world_from_config

    cfg = config.load("configs/sim.yaml", ["loop.mode=fast"])

    class Plain:                 # the World protocol only, no base class
        def __init__(self, world):
            self.w = world
            self.sample_ahead = True

        @property
        def t(self):
            return self.w.t

        def reset(self):
            self.w.reset()

        def advance(self, duration, u):
            self.w.advance(duration, u)

        def sample(self, seq):
            return self.w.sample(seq)

    direct = SimBackend(world_from_config(cfg), 1e-3)
    plain = SimBackend(Plain(world_from_config(cfg)), 1e-3)
    assert isinstance(direct._world, WorldBase) and direct._world is direct.world
    assert isinstance(plain._world, ProtocolWorld) and plain._world.world is plain.world
    assert as_world_base(direct.world) is direct.world
    out = []
    for be in (direct, plain):
        be.open()
        ms = []
        for k in range(300):
            t = k * 1e-3
            m = be.read(t)
            ms.append((m.t, m.seq, m.position, m.p_P, m.p_N, m.true_position))
            u = 2.0 * math.sin(7.0 * t)
            be.write(u, -u, t)
            be.after_cycle(t)
        be.close()
        out.append(ms)
    assert out[0] == out[1]

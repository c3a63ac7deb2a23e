# cython: boundscheck=False, wraparound=False
# (the slot's index is (head % queue_size) * 23 + j, j < 23: always inside the ring)
"""The loop's end of the recording: where each cycle's row goes, as one typed call.

The loop hands every row to a :class:`CycleSink` with ``put(t, seq, y, ..., wakeup_us)``:
the row's values as arguments, in :data:`~epneu_rt.record.fields.FIELD_NAMES` order. Compiled
(setup.py, the types in ``producer.pxd``), that is a C call with C doubles: no tuple, no float
objects, no argument parsing on the 1 kHz path.

* :class:`RingProducer` writes the row straight into its slot of the shared-memory ring of
  :class:`~epneu_rt.record.recorder.Recorder` (float64, the layout in ring.py), then publishes
  the head. Full ring: the row is dropped and counted, or, in simulated time, ``on_full``
  waits for the writer first. After a recording failure the rows are counted as lost.
* :class:`TupleSink` passes the row on as a tuple to any object with ``record(row)`` (the
  in-memory recorder of :func:`epneu_rt.simulate.simulate`, a test's list).

Ordering: the slot's stores must be visible to the writer's CPU before the head that
announces them. The head is published through ``struct.pack_into``, a call the C compiler
cannot see into, so it cannot move the slot's stores after it; x86-64 (TSO) keeps stores in
program order for the other CPUs. On weakly ordered CPUs (ARM) a torn row is possible in
principle, as before.
"""
from __future__ import annotations

import struct
import time

import cython

from .ring import _HEAD, _SLOTS, _T0, _T0SET, _TAIL

__all__ = ["CycleSink", "RingProducer", "TupleSink", "sink_for"]

_U64 = struct.Struct("<Q")
_I64 = struct.Struct("<q")


class CycleSink:
    """Takes one cycle's row per :meth:`put` call; :meth:`record` takes the same row as a tuple."""

    def put(self, t, seq, y, y_true, y_ref, sigma, sigma_dot, sigma_ddot, v_hat, p_P, p_N, u, u_P, u_N,
            u_n, u_d, delta_hat, sigma_star, flags, compute_us, wakeup_us, f_ext_ref, f_ext):
        raise NotImplementedError

    def record(self, row):
        """The row as one tuple in FIELD_NAMES order (not the loop's path: tests, tools)."""
        self.put(*row)


class TupleSink(CycleSink):
    """A sink over any object with ``record(row)``: the row as a tuple, as that object expects."""

    def __init__(self, target):
        self.target = target

    def put(self, t, seq, y, y_true, y_ref, sigma, sigma_dot, sigma_ddot, v_hat, p_P, p_N, u, u_P, u_N,
            u_n, u_d, delta_hat, sigma_star, flags, compute_us, wakeup_us, f_ext_ref, f_ext):
        self.target.record((t, seq, y, y_true, y_ref, sigma, sigma_dot, sigma_ddot, v_hat, p_P, p_N, u, u_P,
                            u_N, u_n, u_d, delta_hat, sigma_star, flags, compute_us, wakeup_us, f_ext_ref, f_ext))


class RingProducer(CycleSink):
    """The producer's side of the recorder's ring (``mm``: the ring's mmap, ``queue_size``
    slots of ``nfields`` float64). ``on_full(head) -> tail``: called when the ring is full (in
    simulated time only), returns the writer's tail once there is room or once it gave up
    waiting (still full: the row is dropped). Without it, never blocks; takes no lock, does no I/O."""

    def __init__(self, mm, queue_size: int, nfields: int, on_full=None):
        if nfields != 23:
            raise ValueError(f"the ring's row has 23 fields (FIELD_NAMES), not {nfields}")
        self.mm = mm
        self.q = int(queue_size)
        self.on_full = on_full
        self.slots = memoryview(mm)[_SLOTS:_SLOTS + self.q * nfields * 8].cast("d")
        self.head = 0           # rows written (the producer's own copy of the ring's head)
        self.tail = 0           # the writer's tail as last read
        self.dropped = 0        # rows not written: the ring was full
        self.lost = 0           # rows after a recording failure (not written)
        self.failed = False
        self._pack_row = struct.Struct("<23d").pack_into
        self._pack_u64 = _U64.pack_into
        self._unpack_u64 = _U64.unpack_from
        self._pack_i64 = _I64.pack_into
        self._time_ns = time.time_ns

    def release(self) -> None:
        """Give the ring's memory back (the mmap can be closed once nothing holds a view)."""
        self.slots = None
        self.failed = True

    def put(self, t, seq, y, y_true, y_ref, sigma, sigma_dot, sigma_ddot, v_hat, p_P, p_N, u, u_P, u_N,
            u_n, u_d, delta_hat, sigma_star, flags, compute_us, wakeup_us, f_ext_ref, f_ext):
        if self.failed:
            self.lost += 1
            return
        head = self.head
        q = self.q
        if head - self.tail >= q:
            self.tail = self._unpack_u64(self.mm, _TAIL)[0]
            if head - self.tail >= q and self.on_full is not None:
                self.tail = self.on_full(head)
            if head - self.tail >= q:
                self.dropped += 1
                return
        i = (head % q) * 23
        if cython.compiled:   # C stores of C doubles into the slot
            s = self.slots
            s[i] = t
            s[i + 1] = seq
            s[i + 2] = y
            s[i + 3] = y_true
            s[i + 4] = y_ref
            s[i + 5] = sigma
            s[i + 6] = sigma_dot
            s[i + 7] = sigma_ddot
            s[i + 8] = v_hat
            s[i + 9] = p_P
            s[i + 10] = p_N
            s[i + 11] = u
            s[i + 12] = u_P
            s[i + 13] = u_N
            s[i + 14] = u_n
            s[i + 15] = u_d
            s[i + 16] = delta_hat
            s[i + 17] = sigma_star
            s[i + 18] = flags
            s[i + 19] = compute_us
            s[i + 20] = wakeup_us
            s[i + 21] = f_ext_ref
            s[i + 22] = f_ext
        else:                 # the pure source: one struct call (takes ints as well)
            self._pack_row(self.mm, _SLOTS + 8 * i, t, seq, y, y_true, y_ref, sigma, sigma_dot, sigma_ddot, v_hat,
                           p_P, p_N, u, u_P, u_N, u_n, u_d, delta_hat, sigma_star, flags, compute_us, wakeup_us, f_ext_ref,
                           f_ext)
        if head == 0:
            self._pack_i64(self.mm, _T0, self._time_ns() - int(t * 1e9))
            self._pack_u64(self.mm, _T0SET, 1)
        head += 1
        self.head = head
        self._pack_u64(self.mm, _HEAD, head)     # after the slot: see the module's "Ordering"


def sink_for(recorder):
    """The sink the loop hands rows to: the recorder's own (``recorder.sink``, a
    :class:`CycleSink`) or a :class:`TupleSink` over its ``record(row)``; None for None."""
    if recorder is None:
        return None
    sink = getattr(recorder, "sink", None)
    if isinstance(sink, CycleSink):
        return sink
    return TupleSink(recorder)

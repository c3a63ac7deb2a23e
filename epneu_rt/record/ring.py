"""The shared-memory ring from the loop to the MCAP writer process: its layout, and the
writer's end of it (:class:`RingReader`). The loop's end is
:class:`~epneu_rt.record.producer.RingProducer` (compiled with the hot path); the process that
owns the ring is :class:`~epneu_rt.record.recorder.Recorder`.

Ring layout
-----------
A 256-byte header of u64 counters (head and tail on separate cache lines: the loop writes
only ``_HEAD`` and ``_T0``/``_T0SET``, the writer everything else), then ``queue_size`` slots
of ``8 * len(FIELD_NAMES)`` bytes (168 B per row). The ring relies on the producer's slot
store being visible before its head store (x86-64 TSO). On weakly ordered CPUs (ARM) a torn
row is possible in principle. Live counters go through the header (``_MSGS``, ``_PEAK``,
``_FAULTS``, ``_NFILES``, ``_STATE``, ``_DURABLE``, ``_ERRNO``), so the recorder's ``stats()``
never talks to the writer.

The offsets keep their leading underscore: they are the ring's internals, shared only by the
three modules that touch the memory (this one, ``producer``, ``recorder``).
"""
from __future__ import annotations

import mmap
import os
import struct

__all__ = ["RingReader", "ring_bytes", "STATE_RUNNING", "STATE_FINISHED", "STATE_ERROR", "MAX_BATCH"]

# --- shared ring layout ---------------------------------------------------------------
_HEAD = 0            # u64 rows ever written by the loop (producer only)
_TAIL = 64           # u64 rows consumed by the writer (consumer only)
_MSGS = 128          # u64 cycle messages written
_PEAK = 136          # u64 peak depth seen by the writer
_FAULTS = 144        # u64 fault messages written
_NFILES = 152        # u64 files opened
_T0 = 160            # i64 unix ns of t = 0 (set by the loop at the first row; 0 = unset)
_T0SET = 168         # u64 1 once _T0 is valid
_STATE = 176         # u64 0 starting, 1 running, 2 finished, 3 error
_DURABLE = 184       # u64 cycle messages handed to the kernel (file flushed after them)
_ERRNO = 192         # u64 errno of the writer's failure (0: none or not an OSError)
_SLOTS = 256

STATE_RUNNING, STATE_FINISHED, STATE_ERROR = 1, 2, 3
#: rows handed to the writer per batch
MAX_BATCH = 2048

_U64 = struct.Struct("<Q")
_I64 = struct.Struct("<q")


def ring_bytes(queue_size: int, nfields: int) -> int:
    """The ring's size in bytes: the header, then ``queue_size`` slots of ``nfields`` float64."""
    return _SLOTS + queue_size * 8 * nfields


class RingReader:
    """The writer process's view of the ring: takes rows, publishes the live counters."""

    def __init__(self, fd: int, size: int, queue_size: int, nfields: int):
        self.mm = mmap.mmap(fd, size)
        os.close(fd)
        self.q = queue_size
        self.row = struct.Struct("<%dd" % nfields)
        self.tail = 0
        self.peak = 0

    def take_arrays(self) -> list:
        """The rows queued so far, oldest first, in batches of at most :data:`MAX_BATCH`, each a
        float64 numpy array ``(k, nfields)`` (a copy: each batch's slots are released, the tail
        advanced, as soon as it is copied)."""
        import numpy as np  # the writer process only
        mm, q, size = self.mm, self.q, self.row.size
        head = _U64.unpack_from(mm, _HEAD)[0]
        depth = head - self.tail
        if depth <= 0:
            return []
        if depth > self.peak:
            self.peak = depth
            _U64.pack_into(mm, _PEAK, depth)
        nf = size // 8
        batches = []
        while self.tail < head:
            start = self.tail % q
            k = min(head - self.tail, q - start, MAX_BATCH)
            arr = np.frombuffer(mm, dtype="<f8", count=k * nf, offset=_SLOTS + start * size).reshape(k, nf).copy()
            self.tail += k
            _U64.pack_into(mm, _TAIL, self.tail)
            batches.append(arr)
        return batches

    def t0_unix_ns(self) -> int | None:
        """Wall-clock ns of loop time 0, once the loop has recorded its first row."""
        if _U64.unpack_from(self.mm, _T0SET)[0]:
            return _I64.unpack_from(self.mm, _T0)[0]
        return None

    def publish(self, *, messages: int | None = None, faults: int | None = None,
                files: int | None = None, state: int | None = None, durable: int | None = None,
                errno: int | None = None) -> None:
        for off, value in ((_MSGS, messages), (_FAULTS, faults), (_NFILES, files), (_DURABLE, durable),
                           (_ERRNO, errno), (_STATE, state)):
            if value is not None:
                _U64.pack_into(self.mm, off, value)

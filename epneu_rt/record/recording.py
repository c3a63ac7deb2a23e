"""MCAP recording of the per-cycle record, off the 1 kHz hot path.

Design
------
* The loop's thread calls :meth:`Recorder.record` with one tuple per cycle. That call
  ``struct.pack_into``-s the row (all fields as float64) into a fixed slot of a
  shared-memory ring buffer (an anonymous ``memfd``/temporary-file ``mmap``) and bumps a head
  counter. It does no file I/O, formats no string, takes no lock and never blocks: when the
  ring is full the row is dropped and counted (``stats()["dropped"]``).
* A separate **writer process** (``python -c ...``, not ``fork``: safe with threads, no GIL
  shared with the loop) polls the ring, JSON-encodes rows with a precompiled bytes format
  string, and writes the MCAP file itself: own chunk builder (mcap's ``Writer.add_message``
  costs ~9 us per message on the reference machine, more than the encoding) serialising
  through :mod:`mcap.records` (``Header``, ``Schema``, ``Channel``, ``Chunk``, ``ChunkIndex``,
  ``Metadata`` ...). The file is a standard chunked, zstd-compressed, fully indexed MCAP
  (summary with schemas, channels, statistics, chunk and metadata indexes); ``mcap`` 's own
  ``make_reader`` / ``StreamReader`` read it (tests check both).
* The writer runs ``SCHED_OTHER`` (or ``SCHED_FIFO`` at ``writer_priority``, below the
  loop's, in realtime runs: a starved writer loses data on SIGKILL) and, when the loop is pinned to a CPU subset,
  moves to the other CPUs. It ignores SIGINT/SIGTERM (a Ctrl-C or a systemd stop reaches the
  whole process group; the loop decides when to close). It finishes the file properly when
  the loop calls :meth:`Recorder.close` **or when the loop process dies** (EOF on its stdin
  pipe, or its parent pid changes), after draining the rows already in the ring.
* Crash safety: a chunk ends when it exceeds ``chunk_size`` bytes, and in any case at least
  every :data:`FLUSH_PERIOD_S` (0.25 s) of wall time and every 0.25 s of log time; the file
  object is flushed to the kernel at each chunk end. Fault messages are flushed at once.
  After a SIGKILL of the whole process group the file therefore holds everything up to the
  last ended chunk (<= 0.25 s, or <= one chunk, plus whatever was still queued in the ring)
  and :func:`read_cycles` reads it with ``truncated=True``. (No fsync: a power cut can lose
  what the kernel had not written back yet.)

Encoding
--------
Channel :data:`~epneu_rt.fields.CYCLE_TOPIC`: message encoding ``json``, schema encoding
``jsonschema`` (an object with one property per :data:`~epneu_rt.fields.CYCLE_FIELDS` entry,
type and description from there), so Foxglove can plot every field. ``log_time`` =
``publish_time`` = the row's ``t`` in ns (loop time from 0; negative clamps to 0). Floats are
written with :data:`FLOAT_DIGITS` (12) significant digits (``%.12g``: 3x faster than
round-trip ``repr`` on the reference machine; relative error <= 5e-13); integer fields
(``seq``, ``flags``) exactly. NaN/inf are written as ``null`` and read back as NaN.

Channel :data:`~epneu_rt.fields.FAULT_TOPIC`: json/jsonschema, ``{"t", "kind", "detail"}``.

Metadata records (in every file): each entry of ``metadata`` (e.g. ``"config"``,
``"design"``) with every value JSON-encoded; ``"recording"`` (``run_id``, ``segment``,
``fields``, ``start_unix_ns`` = wall clock at :meth:`Recorder.start`, ``first_file``...); and,
once the first row is recorded, ``"clock"`` with ``t0_unix_ns`` = wall-clock time of loop
time ``t = 0`` (taken at the first ``record()``), so absolute time = ``t0_unix_ns + t*1e9``.

Rotation
--------
``rotate_mb`` (MB of 10^6 bytes, checked at chunk ends) and/or ``rotate_s`` (seconds of log
time, split exactly at ``t_first + k*rotate_s``) start a new file: ``run.mcap``, then
``run.001.mcap``, ``run.002.mcap``, ... in the same folder, each a complete MCAP file with the
schemas, channels and all metadata. :func:`read_cycles` given the first file (or a list)
stitches the set; it only takes siblings carrying the same ``run_id`` (stale files of an
earlier run are ignored).

Measured (reference machine: 2-vCPU Xeon VM at 2.1 GHz, Python 3.11; where repr(float)
costs ~1 us. ``tests/test_recording.py`` prints the figures on every run)
-----------------------------------------------------------------------------------------
* ``record()``: p50 0.9-1.5 us, p99 3-4.7 us (timer read included). It allocates only the
  call's argument tuple and small ints (no strings, no buffers).
* writer throughput: ~94 k rows/s draining a pre-filled ring alone; 30-90 k rows/s (typically
  ~60 k) while the producer saturates the other core. Per row: ~6.5 us ``%.12g`` formatting,
  ~1.8 us zstd, ~1.5 us framing/indexing. (Full ``repr`` precision would cost ~2x.)
* chunk end + flush: every 64 KiB of JSON (~155 rows, ~0.16 s at 1 kHz) or 0.25 s, whichever
  first.
* SIGKILL of the whole process group (writer included): 0.03-0.13 s of data lost at ~1 kHz
  (50-120 rows), ~0.01 s at 15 kHz.

Memory ordering: the ring relies on the producer's slot store being visible before its
head store (x86-64 TSO). On weakly ordered CPUs (ARM) a torn row is possible in principle.
The ring lives in memory: ``queue_size * 8 * len(FIELD_NAMES)`` bytes (168 B per row).
"""
from __future__ import annotations

import array
import dataclasses
import json
import math
import mmap
import os
import select
import signal
import struct
import subprocess
import sys
import tempfile
import time
import uuid
import zlib
from typing import Any, Iterable, Sequence

from ..errors import EpneuError
from .fields import CYCLE_FIELDS, CYCLE_TOPIC, FAULT_TOPIC, FIELD_NAMES

__all__ = ["Recorder", "CycleLog", "read_cycles", "RecordingError", "rotated_name",
           "cycle_schema", "FLUSH_PERIOD_S", "FLOAT_DIGITS"]

#: a chunk ends (and the file is flushed) at least this often, in wall time and in log time
FLUSH_PERIOD_S = 0.25
#: significant digits of floats in the JSON messages
FLOAT_DIGITS = 12
#: rows handled per writer batch
_MAX_BATCH = 2048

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
_SLOTS = 256

_U64 = struct.Struct("<Q")
_I64 = struct.Struct("<q")
_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(EpneuError, OSError):
    """The recorder could not start or the writer process failed."""


def rotated_name(path: str, index: int) -> str:
    """Name of file ``index`` of a rotated set: 0 -> ``run.mcap``, 1 -> ``run.001.mcap``..."""
    if index == 0:
        return path
    stem, ext = os.path.splitext(path)
    return f"{stem}.{index:03d}{ext or '.mcap'}"


def _jsonable(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf -> None, tuples -> lists, numpy -> Python, other -> str."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):          # numpy arrays and scalars
        return _jsonable(obj.tolist())
    return str(obj)


def cycle_schema(fields: Sequence[tuple[str, str, str]] = CYCLE_FIELDS) -> dict:
    """The JSON Schema of a cycle message (one property per field)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "epneu_rt.Cycle",
        "description": "One control cycle of epneu-rt; null stands for NaN.",
        "type": "object",
        "properties": {name: {"type": typ, "description": desc} for name, typ, desc in fields},
    }


FAULT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "epneu_rt.Fault",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "loop time, s"},
        "kind": {"type": "string", "description": "fault kind"},
        "detail": {"type": "object", "description": "fault details"},
    },
}


# ======================================================================================
# Loop side
# ======================================================================================
class Recorder:
    """Records cycle rows to MCAP through a writer process. See the module docstring."""

    def __init__(self, path: str, *, metadata: dict[str, dict], queue_size: int = 8192,
                 chunk_size: int = 65536, rotate_mb: float = 0.0, rotate_s: float = 0.0,
                 block_when_full: bool = False, writer_priority: int = 0):
        """``block_when_full``: for simulated time only - record() waits for the writer
        instead of dropping (the 1 kHz realtime loop must never use it).
        ``writer_priority``: > 0 runs the writer SCHED_FIFO at that priority (below the
        loop's): on a loaded machine a SCHED_OTHER writer can starve for seconds, and
        what it has not written is lost on SIGKILL. 0 = SCHED_OTHER."""
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        for name, value in (metadata or {}).items():
            if not isinstance(value, dict):
                raise TypeError(f"metadata[{name!r}] must be a dict, got {type(value).__name__}")
        self.path = os.fspath(path)
        self.metadata = metadata or {}
        self.queue_size = int(queue_size)
        self.chunk_size = int(chunk_size)
        self.rotate_mb = float(rotate_mb)
        self.rotate_s = float(rotate_s)
        self.block_when_full = bool(block_when_full)
        self.writer_priority = int(writer_priority)
        self.nfields = len(FIELD_NAMES)
        self._row = struct.Struct("<%dd" % self.nfields)
        self._proc: subprocess.Popen | None = None
        self._mm: mmap.mmap | None = None
        self._closed = False
        self._final: dict | None = None
        self._dropped = lambda: 0
        self.writer_pid: int | None = None

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        """Start the writer process; returns once it has opened the file (raises otherwise)."""
        if self._proc is not None:
            raise RecordingError("recorder already started")
        size = _SLOTS + self.queue_size * self._row.size
        if hasattr(os, "memfd_create"):
            fd = os.memfd_create("epneu-ring", 0)
        else:  # pragma: no cover - non-Linux
            tmpdir = "/dev/shm" if os.path.isdir("/dev/shm") else None
            fh = tempfile.TemporaryFile(dir=tmpdir)
            fd = os.dup(fh.fileno())
            fh.close()
        try:
            os.ftruncate(fd, size)
            self._mm = mmap.mmap(fd, size)
            d = os.path.dirname(os.path.abspath(self.path))
            os.makedirs(d, exist_ok=True)
            pkg_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            env = dict(os.environ)
            env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            try:
                parent_cpus = sorted(os.sched_getaffinity(0))
            except (AttributeError, OSError):  # pragma: no cover
                parent_cpus = []
            config = {
                "fd": fd, "size": size, "path": os.path.abspath(self.path),
                "queue_size": self.queue_size, "chunk_size": self.chunk_size,
                "rotate_mb": self.rotate_mb, "rotate_s": self.rotate_s,
                "fields": [list(f) for f in CYCLE_FIELDS], "ppid": os.getpid(),
                "parent_cpus": parent_cpus, "writer_priority": self.writer_priority,
                "metadata": {name: {str(k): json.dumps(_jsonable(v)) for k, v in value.items()}
                             for name, value in self.metadata.items()},
                "recording": {"run_id": uuid.uuid4().hex, "start_unix_ns": time.time_ns(),
                              "first_file": os.path.basename(self.path),
                              "fields": list(FIELD_NAMES), "queue_size": self.queue_size,
                              "chunk_size": self.chunk_size, "rotate_mb": self.rotate_mb,
                              "rotate_s": self.rotate_s, "float_digits": FLOAT_DIGITS,
                              "writer": "epneu_rt.record.recording"},
            }
            self._proc = subprocess.Popen(
                [sys.executable, "-c", "from epneu_rt.record.recording import _writer_main; _writer_main()"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,), env=env,
                close_fds=True)
        finally:
            os.close(fd)
        self.writer_pid = self._proc.pid
        blob = json.dumps(config).encode()
        try:
            self._proc.stdin.write(_U64.pack(len(blob)) + blob)
            self._proc.stdin.flush()
        except OSError:
            pass
        line = self._read_line(timeout=30.0)
        if not line.startswith(b"READY"):
            self._proc.kill()
            self._proc.wait()
            msg = line.decode(errors="replace").strip() or "writer process exited"
            raise RecordingError(f"recorder: cannot record to {self.path}: {msg}")
        self._install_hot_path()

    def _read_line(self, timeout: float) -> bytes:
        out = self._proc.stdout
        end = time.monotonic() + timeout
        buf = b""
        fd = out.fileno()
        while not buf.endswith(b"\n"):
            left = end - time.monotonic()
            if left <= 0:
                break
            r, _, _ = select.select([fd], [], [], left)
            if not r:
                break
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            buf += chunk
        return buf

    def _install_hot_path(self) -> None:
        mm = self._mm
        pack_row = self._row.pack_into
        pack_u64 = _U64.pack_into
        pack_i64 = _I64.pack_into
        unpack_u64 = _U64.unpack_from
        q = self.queue_size
        slot = self._row.size
        time_ns = time.time_ns
        head = 0
        tail = 0
        dropped = 0

        def record(row):
            nonlocal head, tail, dropped
            if head - tail >= q:
                tail = unpack_u64(mm, _TAIL)[0]
                if head - tail >= q:
                    dropped += 1
                    return
            pack_row(mm, _SLOTS + (head % q) * slot, *row)
            if head == 0:
                pack_i64(mm, _T0, time_ns() - int(row[0] * 1e9))
                pack_u64(mm, _T0SET, 1)
            head += 1
            pack_u64(mm, _HEAD, head)

        def get_dropped():
            return dropped

        if self.block_when_full:
            proc = self._proc
            sleep = time.sleep

            def record_blocking(row):
                # simulated time (fast mode): wait for the writer instead of dropping
                nonlocal tail
                while head - tail >= q:
                    tail = unpack_u64(mm, _TAIL)[0]
                    if head - tail < q or proc.poll() is not None:
                        break
                    sleep(0.0005)
                record(row)

            self.record = record_blocking
        else:
            self.record = record          # instance attribute: no bound-method creation per call
        self._dropped = get_dropped

    def record(self, row: tuple) -> None:
        """HOT PATH: queue one row (``len(row) == len(FIELD_NAMES)``, numbers; NaN allowed).

        Replaced by a closure in :meth:`start`; calling it before start is an error."""
        raise RecordingError("Recorder.record() called before start()")

    def record_fault(self, t: float, kind: str, detail: dict) -> None:
        """Write one fault message on FAULT_TOPIC (rare; formats JSON in the caller)."""
        if self._proc is None or self._closed:
            return
        payload = json.dumps(_jsonable({"t": t, "kind": str(kind), "detail": detail or {}})).encode()
        ns = max(0, int(round(t * 1e9))) if isinstance(t, (int, float)) and math.isfinite(t) else 0
        try:
            self._proc.stdin.write(b"F" + _U64.pack(ns) + _U64.pack(len(payload)) + payload)
            self._proc.stdin.flush()
        except (OSError, ValueError):
            pass

    def close(self, timeout: float = 10.0) -> dict:
        """Drain the ring, finish the file(s), stop the writer; returns :meth:`stats`. Idempotent."""
        if self._final is not None:
            return dict(self._final)
        self._closed = True
        extra: dict = {}
        if self._proc is not None:
            try:
                self._proc.stdin.close()          # EOF = drain and finish
            except OSError:
                pass
            line = b""
            deadline = time.monotonic() + timeout
            while True:
                part = self._read_line(max(0.0, deadline - time.monotonic()))
                line += part
                if not part or line.endswith(b"\n"):
                    break
            try:
                self._proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
                extra["error"] = f"writer did not finish within {timeout} s (killed)"
            try:
                extra.update(json.loads(line.decode().strip().splitlines()[-1]))
            except (ValueError, IndexError):
                extra.setdefault("error", f"writer exited with code {self._proc.returncode}")
            self._proc.stdout.close()
        self._final = self.stats()
        self._final.update({k: v for k, v in extra.items() if k in ("files", "error", "bytes")})
        self._final.setdefault("error", None)
        return dict(self._final)

    def stats(self) -> dict:
        """Counters so far (live while running)."""
        if self._final is not None:
            return dict(self._final)
        mm = self._mm
        dropped = self._dropped()
        if mm is None:
            return {"path": self.path, "files": [], "messages": 0, "dropped": dropped,
                    "peak_queue": 0, "fault_messages": 0}
        nfiles = _U64.unpack_from(mm, _NFILES)[0]
        peak = _U64.unpack_from(mm, _PEAK)[0]
        if dropped:
            peak = self.queue_size
        return {"path": self.path, "files": [rotated_name(self.path, i) for i in range(max(1, nfiles))],
                "messages": _U64.unpack_from(mm, _MSGS)[0], "dropped": dropped,
                "peak_queue": peak, "fault_messages": _U64.unpack_from(mm, _FAULTS)[0]}

    def __enter__(self) -> "Recorder":
        if self._proc is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ======================================================================================
# Writer side: a minimal, fast MCAP file writer (serialisation through mcap.records)
# ======================================================================================
class _McapFile:
    """One chunked, indexed MCAP file. Messages are added in bulk as pre-built records."""

    def __init__(self, path: str, chunk_size: int):
        from mcap import records as R
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        try:
            import zstandard
            self._compress, self._compression = zstandard.ZstdCompressor(level=1).compress, "zstd"
        except ImportError:  # pragma: no cover
            self._compress, self._compression = None, ""
        self.R, self.Opcode, self.RB = R, Opcode, RecordBuilder
        self.path = path
        self.chunk_size = chunk_size
        self.f = open(path, "wb")
        self.pos = 0
        self.schemas: list = []
        self.channels: list = []
        self.chunk_indexes = array.array("Q")  # packed, see end_chunk()
        self.chunk_count = 0
        self.metadata_indexes: list = []
        self.channel_counts: dict[int, int] = {}
        self.message_count = 0
        self.start_time = None
        self.end_time = 0
        self.metadata_count = 0
        # chunk in progress
        self.parts: list[bytes] = []
        self.csize = 0
        self.cindex: dict[int, list] = {}   # channel -> [log_times list, offsets list]
        self.cstart = None
        self.cend = 0
        self._write(_MAGIC)
        self._record(R.Header(profile="", library="epneu-rt"))

    def _write(self, data: bytes) -> None:
        self.f.write(data)
        self.pos += len(data)

    def _record(self, rec) -> bytes:
        b = self.RB()
        rec.write(b)
        data = b.end()
        self._write(data)
        return data

    def add_schema(self, sid: int, name: str, encoding: str, data: bytes) -> None:
        s = self.R.Schema(id=sid, name=name, encoding=encoding, data=data)
        self.schemas.append(s)
        self._record(s)

    def add_channel(self, cid: int, topic: str, encoding: str, sid: int) -> None:
        c = self.R.Channel(id=cid, topic=topic, message_encoding=encoding, schema_id=sid, metadata={})
        self.channels.append(c)
        self.channel_counts[cid] = 0
        self._record(c)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self.pos
        rec = self._record(self.R.Metadata(name=name, metadata=data))
        self.metadata_indexes.append(self.R.MetadataIndex(offset=offset, length=len(rec), name=name))
        self.metadata_count += 1

    def add_messages(self, cid: int, records: list[bytes], times: list[int], sizes: list[int]) -> None:
        """Append pre-built Message records (``records``: header+data pairs flattened)."""
        if not times:
            return
        idx = self.cindex.get(cid)
        if idx is None:
            idx = self.cindex[cid] = [[], []]
        off = self.csize
        offs = idx[1]
        for s in sizes:
            offs.append(off)
            off += s
        idx[0].extend(times)
        self.parts.extend(records)
        self.csize = off
        n = len(times)
        self.channel_counts[cid] += n
        self.message_count += n
        lo, hi = min(times), max(times)
        self.cstart = lo if self.cstart is None else min(self.cstart, lo)
        self.cend = max(self.cend, hi)
        self.start_time = lo if self.start_time is None else min(self.start_time, lo)
        self.end_time = max(self.end_time, hi)

    def end_chunk(self) -> None:
        if not self.parts:
            return
        R = self.R
        raw = b"".join(self.parts)
        if self._compress is not None:
            comp = self._compress(raw)
        else:  # pragma: no cover
            comp = raw
        chunk = R.Chunk(compression=self._compression, data=comp, message_start_time=self.cstart,
                        message_end_time=self.cend, uncompressed_crc=zlib.crc32(raw),
                        uncompressed_size=len(raw))
        start = self.pos
        crec = self._record(chunk)
        mi_start = self.pos
        mi_offsets = {}
        pieces = []
        o = mi_start
        for cid, (ts, offs) in self.cindex.items():
            body = b"".join(struct.pack("<QQ", t, of) for t, of in zip(ts, offs))
            rec = struct.pack("<BQHI", self.Opcode.MESSAGE_INDEX, 2 + 4 + len(body), cid, len(body)) + body
            mi_offsets[cid] = o
            o += len(rec)
            pieces.append(rec)
        self._write(b"".join(pieces))
        # kept as packed integers (~100 bytes a chunk, not ~1.2 kB of ChunkIndex objects):
        # a daemon writes 4 chunks a second for hours; the records are built in finish()
        ci = self.chunk_indexes
        ci.extend((self.cstart, self.cend, start, len(crec), o - mi_start, len(comp), len(raw),
                   len(mi_offsets)))
        for cid, off in mi_offsets.items():
            ci.extend((cid, off))
        self.chunk_count += 1
        self.parts = []
        self.csize = 0
        self.cindex = {}
        self.cstart = None
        self.cend = 0

    def _chunk_index_records(self):
        ci, i, R = self.chunk_indexes, 0, self.R
        while i < len(ci):
            cstart, cend, start, clen, milen, csize, usize, n = ci[i:i + 8]
            i += 8
            offsets = {int(ci[i + 2 * j]): int(ci[i + 2 * j + 1]) for j in range(n)}
            i += 2 * n
            yield R.ChunkIndex(message_start_time=cstart, message_end_time=cend, chunk_start_offset=start,
                               chunk_length=clen, message_index_offsets=offsets, message_index_length=milen,
                               compression=self._compression, compressed_size=csize, uncompressed_size=usize)

    def flush(self) -> None:
        self.end_chunk()
        self.f.flush()

    def finish(self) -> None:
        R, Op = self.R, self.Opcode
        self.end_chunk()
        self._record(R.DataEnd(data_section_crc=0))
        summary_start = self.pos
        b = self.RB()
        offsets = []

        def group(opcode, recs):
            g0 = b.count
            for r in recs:
                r.write(b)
            if b.count > g0:
                offsets.append(R.SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                               group_length=b.count - g0))

        group(Op.SCHEMA, self.schemas)
        group(Op.CHANNEL, self.channels)
        stats = R.Statistics(message_count=self.message_count, schema_count=len(self.schemas),
                             channel_count=len(self.channels), attachment_count=0,
                             metadata_count=self.metadata_count, chunk_count=self.chunk_count,
                             message_start_time=self.start_time or 0, message_end_time=self.end_time,
                             channel_message_counts=dict(self.channel_counts))
        group(Op.STATISTICS, [stats])
        group(Op.CHUNK_INDEX, self._chunk_index_records())
        group(Op.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Op.FOOTER, 20, summary_start if summary else 0,
                                     summary_offset_start), crc)
        self._write(summary)
        self._record(R.Footer(summary_start=summary_start if summary else 0,
                              summary_offset_start=summary_offset_start, summary_crc=crc))
        self._write(_MAGIC)
        self.f.close()


class _Writer:
    """The writer process's state: ring consumer, encoder, file rotation."""

    def __init__(self, cfg: dict):
        self.cfg = cfg
        self.fields = [tuple(f) for f in cfg["fields"]]
        self.n = len(self.fields)
        self.q = cfg["queue_size"]
        self.row = struct.Struct("<%dd" % self.n)
        self.mm = mmap.mmap(cfg["fd"], cfg["size"])
        os.close(cfg["fd"])
        self.path = cfg["path"]
        self.chunk_size = cfg["chunk_size"]
        self.rotate_bytes = cfg["rotate_mb"] * 1e6
        self.rotate_s = cfg["rotate_s"]
        parts = []
        self.int_cols = []
        for i, (name, typ, _desc) in enumerate(self.fields):
            sep = "" if i == 0 else ","
            if typ == "integer":
                parts.append('%s"%s":%%d' % (sep, name))
                self.int_cols.append(i)
            else:
                parts.append('%s"%s":%%.%dg' % (sep, name, FLOAT_DIGITS))
        self.fmt = ("{" + "".join(parts) + "}").encode()
        self.names = [f[0] for f in self.fields]
        if any("nan" in nm or "inf" in nm for nm in self.names):
            raise ValueError("field names must not contain 'nan' or 'inf' (NaN detection)")
        self.hdr = struct.Struct("<BQHIQQ").pack   # Message: opcode, len, channel, seq, log, pub
        self.seq = 0
        self.messages = 0
        self.faults = 0
        self.peak = 0
        self.tail = 0
        self.files: list[str] = []
        self.file: _McapFile | None = None
        self.file_t0 = None            # log time (s) at which the current file's segment began
        self.t0_unix_ns = None
        self.last_flush_wall = time.monotonic()
        self.last_flush_t = None
        self.last_t = None
        self.error = None

    # -- files ------------------------------------------------------------------------
    def open_next(self) -> None:
        if self.file is not None:
            self.file.finish()
        idx = len(self.files)
        path = rotated_name(self.path, idx)
        f = _McapFile(path, self.chunk_size)
        f.add_schema(1, "epneu_rt.Cycle", "jsonschema", json.dumps(cycle_schema(self.fields)).encode())
        f.add_schema(2, "epneu_rt.Fault", "jsonschema", json.dumps(FAULT_SCHEMA).encode())
        f.add_channel(1, CYCLE_TOPIC, "json", 1)
        f.add_channel(2, FAULT_TOPIC, "json", 2)
        rec = dict(self.cfg["recording"], segment=idx)
        f.add_metadata("recording", {k: json.dumps(v) for k, v in rec.items()})
        for name, value in self.cfg["metadata"].items():
            f.add_metadata(name, value)
        if self.t0_unix_ns is not None:
            f.add_metadata("clock", self._clock())
        f.f.flush()
        self.file = f
        self.files.append(path)
        _U64.pack_into(self.mm, _NFILES, len(self.files))

    def _clock(self) -> dict:
        return {"t0_unix_ns": json.dumps(self.t0_unix_ns),
                "source": json.dumps("wall clock at the first record() minus its t")}

    def maybe_clock(self) -> None:
        if self.t0_unix_ns is None and _U64.unpack_from(self.mm, _T0SET)[0]:
            self.t0_unix_ns = _I64.unpack_from(self.mm, _T0)[0]
            self.file.add_metadata("clock", self._clock())

    def flush(self) -> None:
        self.file.flush()
        self.last_flush_wall = time.monotonic()
        self.last_flush_t = self.last_t
        if self.rotate_bytes > 0 and self.file.pos >= self.rotate_bytes and self.file.message_count:
            self.open_next()

    # -- rows -------------------------------------------------------------------------
    def encode(self, rows: list[tuple]) -> tuple[list[bytes], list[int], list[int]]:
        fmt, hdr = self.fmt, self.hdr
        out: list[bytes] = []
        ap = out.append
        times: list[int] = []
        tap = times.append
        sizes: list[int] = []
        sap = sizes.append
        seq = self.seq
        for r in rows:
            try:
                d = fmt % r
                if b"nan" in d or b"inf" in d:      # field names contain neither (checked)
                    d = self.slow(r)
            except (ValueError, OverflowError):
                d = self.slow(r)
            t = r[0]
            ns = int(t * 1e9 + 0.5) if t > 0 else 0
            n = len(d)
            seq += 1
            ap(hdr(5, 22 + n, 1, seq & 0xFFFFFFFF, ns, ns))
            ap(d)
            tap(ns)
            sap(31 + n)
        self.seq = seq
        return out, times, sizes

    def slow(self, r: tuple) -> bytes:
        items = []
        for i, (name, v) in enumerate(zip(self.names, r)):
            if not math.isfinite(v):
                s = "null"
            elif i in self.int_cols:
                s = "%d" % v
            else:
                s = "%.*g" % (FLOAT_DIGITS, v)
            items.append('"%s":%s' % (name, s))
        return ("{" + ",".join(items) + "}").encode()

    def write_rows(self, rows: list[tuple]) -> None:
        # time rotation: split where t crosses the segment boundary
        while rows:
            if self.file_t0 is None:
                self.file_t0 = rows[0][0]
            cut = len(rows)
            if self.rotate_s > 0:
                limit = self.file_t0 + self.rotate_s
                if rows[-1][0] >= limit:
                    cut = next(i for i, r in enumerate(rows) if r[0] >= limit)
            if cut:
                self._write_part(rows[:cut])
            if cut == len(rows):
                return
            rows = rows[cut:]
            self.file_t0 += self.rotate_s * max(1, math.floor((rows[0][0] - self.file_t0) / self.rotate_s))
            self.open_next()

    def _write_part(self, rows: list[tuple]) -> None:
        f = self.file
        step = max(1, self.chunk_size // 400)
        for i in range(0, len(rows), step):
            part = rows[i:i + step]
            recs, times, sizes = self.encode(part)
            f.add_messages(1, recs, times, sizes)
            self.messages += len(part)
            self.last_t = part[-1][0]
            if self.last_flush_t is None:
                self.last_flush_t = part[0][0]
            if f.csize > self.chunk_size:
                self.flush()
                f = self.file
            elif self.last_t - self.last_flush_t >= FLUSH_PERIOD_S:
                self.flush()
                f = self.file

    def fault(self, ns: int, payload: bytes) -> None:
        self.seq += 1
        self.file.add_messages(2, [self.hdr(5, 22 + len(payload), 2, self.seq & 0xFFFFFFFF, ns, ns), payload],
                               [ns], [31 + len(payload)])
        self.faults += 1
        self.flush()

    def poll_ring(self) -> int:
        head = _U64.unpack_from(self.mm, _HEAD)[0]
        depth = head - self.tail
        if depth <= 0:
            return 0
        if depth > self.peak:
            self.peak = depth
        done = 0
        while self.tail < head:
            start = self.tail % self.q
            k = min(head - self.tail, self.q - start, _MAX_BATCH)
            off = _SLOTS + start * self.row.size
            blob = self.mm[off:off + k * self.row.size]
            self.tail += k
            _U64.pack_into(self.mm, _TAIL, self.tail)
            self.write_rows(list(self.row.iter_unpack(blob)))
            done += k
        _U64.pack_into(self.mm, _MSGS, self.messages)
        _U64.pack_into(self.mm, _PEAK, self.peak)
        return done


def _writer_main() -> None:  # pragma: no cover - runs in the writer process (tested end to end)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    stdin = sys.stdin.buffer.fileno()
    stdout = sys.stdout.buffer
    buf = b""
    while len(buf) < 8 or len(buf) < 8 + _U64.unpack_from(buf, 0)[0]:
        chunk = os.read(stdin, 1 << 16)
        if not chunk:
            return
        buf += chunk
    n = _U64.unpack_from(buf, 0)[0]
    cfg = json.loads(buf[8:8 + n])
    buf = buf[8 + n:]
    try:
        prio = int(cfg.get("writer_priority", 0))
        if prio > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        allcpus = set(range(os.cpu_count() or 1))
        other = allcpus - set(cfg["parent_cpus"])
        if cfg["parent_cpus"] and other and set(cfg["parent_cpus"]) != allcpus:
            os.sched_setaffinity(0, other)
    except (AttributeError, OSError):
        pass
    try:
        w = _Writer(cfg)
        w.open_next()
    except Exception as exc:
        stdout.write(f"ERROR {type(exc).__name__}: {exc}\n".encode())
        stdout.flush()
        return
    _U64.pack_into(w.mm, _STATE, 1)
    stdout.write(b"READY\n")
    stdout.flush()
    ppid = cfg["ppid"]
    eof = False
    last_ppid_check = time.monotonic()
    try:
        while True:
            got = w.poll_ring()
            w.maybe_clock()
            now = time.monotonic()
            if now - w.last_flush_wall >= FLUSH_PERIOD_S:
                w.flush()
            if now - last_ppid_check > 0.2:
                last_ppid_check = now
                if os.getppid() != ppid:
                    eof = True
            if eof:
                if w.poll_ring() == 0:
                    break
                continue
            r, _, _ = select.select([stdin], [], [], 0 if got else 0.002)
            if r:
                chunk = os.read(stdin, 1 << 16)
                if not chunk:
                    eof = True
                buf += chunk
                while len(buf) >= 17 and buf[:1] == b"F":
                    ns = _U64.unpack_from(buf, 1)[0]
                    ln = _U64.unpack_from(buf, 9)[0]
                    if len(buf) < 17 + ln:
                        break
                    w.poll_ring()          # rows queued before the fault first
                    w.fault(ns, buf[17:17 + ln])
                    _U64.pack_into(w.mm, _FAULTS, w.faults)
                    buf = buf[17 + ln:]
        w.maybe_clock()
    except Exception as exc:
        w.error = f"{type(exc).__name__}: {exc}"
    try:
        w.file.finish()
        _U64.pack_into(w.mm, _STATE, 2 if w.error is None else 3)
    except Exception as exc:
        w.error = w.error or f"{type(exc).__name__}: {exc}"
    _U64.pack_into(w.mm, _MSGS, w.messages)
    _U64.pack_into(w.mm, _FAULTS, w.faults)
    try:
        stdout.write((json.dumps({"messages": w.messages, "fault_messages": w.faults,
                                  "peak_queue": w.peak, "files": w.files, "error": w.error}) + "\n").encode())
        stdout.flush()
    except OSError:
        pass


# ======================================================================================
# Reading
# ======================================================================================
@dataclasses.dataclass
class CycleLog:
    """A cycle log read back. ``data[:, i]`` is field ``names[i]``; NaN where null."""

    names: tuple
    data: Any                       # numpy float array (n, len(names))
    metadata: dict
    faults: list
    truncated: bool
    files: list = dataclasses.field(default_factory=list)

    def column(self, name: str):
        try:
            return self.data[:, self.names.index(name)]
        except ValueError:
            raise KeyError(f"no field {name!r} in this log (fields: {', '.join(self.names)})") from None

    def __len__(self) -> int:
        return int(self.data.shape[0])


def _rotated_set(first: str) -> list[str]:
    files = [first]
    i = 1
    while os.path.exists(rotated_name(first, i)):
        files.append(rotated_name(first, i))
        i += 1
    return files


def _read_one(path: str):
    """-> (metadata, cycle message data list, faults, truncated)."""
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message, Metadata, Footer
    topics: dict[int, str] = {}
    meta: dict[str, dict] = {}
    cycles: list[bytes] = []
    faults: list[dict] = []
    truncated = True
    with open(path, "rb") as fh:
        reader = StreamReader(fh, record_size_limit=1 << 31)
        it = reader.records
        try:
            for rec in it:
                if isinstance(rec, Message):
                    topic = topics.get(rec.channel_id)
                    if topic == CYCLE_TOPIC:
                        cycles.append(rec.data)
                    elif topic == FAULT_TOPIC:
                        try:
                            faults.append(json.loads(rec.data))
                        except ValueError:
                            pass
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Metadata):
                    decoded = {}
                    for k, v in rec.metadata.items():
                        try:
                            decoded[k] = json.loads(v)
                        except ValueError:
                            decoded[k] = v
                    meta.setdefault(rec.name, decoded)
                elif isinstance(rec, Footer):
                    truncated = False
        except Exception as exc:  # a cut file ends with EndOfFile / a short record
            if not meta and not cycles and not topics:
                raise ValueError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
            truncated = True
    return meta, cycles, faults, truncated


def read_cycles(path: "str | os.PathLike | Iterable[str]") -> CycleLog:
    """Read a cycle log: one file, the first file of a rotated set, or a list of files.

    Tolerant: a file cut short (killed writer) yields the messages of its complete chunks and
    ``truncated=True``. Raises ``FileNotFoundError`` for a missing file and ``ValueError``
    for a file that is not MCAP at all."""
    import numpy as np
    if isinstance(path, (str, os.PathLike)):
        first = os.fspath(path)
        if not os.path.exists(first):
            raise FileNotFoundError(first)
        files = _rotated_set(first)
        explicit = False
    else:
        files = [os.fspath(p) for p in path]
        if not files:
            raise ValueError("read_cycles: empty list of files")
        explicit = True
    metadata: dict = {}
    blobs: list[bytes] = []
    faults: list = []
    truncated = False
    used: list[str] = []
    run_id = None
    for i, f in enumerate(files):
        meta, cycles, fl, trunc = _read_one(f)
        rid = meta.get("recording", {}).get("run_id")
        if i == 0:
            run_id = rid
        elif not explicit and rid != run_id:
            break          # a stale sibling of an earlier run
        for k, v in meta.items():
            metadata.setdefault(k, v)
        blobs.extend(cycles)
        faults.extend(fl)
        truncated = truncated or trunc
        used.append(f)
    names = tuple(metadata.get("recording", {}).get("fields") or FIELD_NAMES)
    rows = []
    from operator import itemgetter
    get = itemgetter(*names)
    step = 20000
    for i in range(0, len(blobs), step):
        decoded = json.loads(b"[" + b",".join(blobs[i:i + step]) + b"]")
        for d in decoded:
            try:
                rows.append(get(d))
            except KeyError:
                rows.append(tuple(d.get(n) for n in names))
    data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    for fault in faults:
        if isinstance(fault, dict) and fault.get("t") is None:
            fault["t"] = float("nan")
    return CycleLog(names=names, data=data, metadata=metadata, faults=faults,
                    truncated=truncated, files=used)

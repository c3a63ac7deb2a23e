"""The MCAP writer process: drains the shared-memory ring (:mod:`epneu_rt.record.ring`),
encodes each batch of rows as binary cycle messages (:mod:`epneu_rt.record.cdr`) and writes
them in chunks through :class:`~epneu_rt.record.mcapfile.McapFile`.

Started by :meth:`Recorder.start <epneu_rt.record.recorder.Recorder.start>` as
``python -c "from epneu_rt.record.writer import main; main()"``.

Process
-------
* Scheduling through :class:`epneu_rt.realtime.RealtimeSetup`: ``SCHED_FIFO`` at
  ``writer_priority`` when > 0 (below the loop's, realtime runs: a starved writer loses data
  on SIGKILL), else ``SCHED_OTHER``; when the loop is pinned to a CPU subset, the other CPUs.
* It ignores SIGINT/SIGTERM (a Ctrl-C or a systemd stop reaches the whole process group; the
  loop decides when to close). It finishes the file properly when the loop closes its stdin
  **or when the loop process dies** (EOF on stdin, or its parent pid changes), after draining
  the rows already in the ring.

File
----
A standard chunked, zstd-compressed (when ``zstandard`` is installed, else uncompressed),
fully indexed MCAP (summary with schemas, channels, statistics, chunk and metadata indexes;
a message index after every chunk; chunk, data-section and summary CRCs). Header library
``epneu-rt``.

Channel :data:`~epneu_rt.record.fields.CYCLE_TOPIC`: message encoding ``cdr``, schema
``epneu_rt/msg/Cycle`` in encoding ``ros2msg`` (:func:`epneu_rt.record.cdr.definition`: one
typed field per stored field of :data:`~epneu_rt.record.fields.MESSAGE_LAYOUT`), so Foxglove
plots every field natively. Each message is the fixed 76-byte CDR layout of one row (the
signals float32, the timing in whole microseconds; ``t``, ``u``, ``u_N`` and ``u_d`` are not
stored but derived by the reader, see :mod:`epneu_rt.record.cdr`): a batch of rows from the
ring becomes one numpy structured array, no per-field formatting, no per-message Python call.
``log_time`` = ``publish_time`` = the row's ``t`` in ns (loop time from 0; the loop's t is
never negative); ``sequence`` counts the messages of both channels. Channel
:data:`~epneu_rt.record.fields.FAULT_TOPIC`: json/jsonschema, ``{"t", "kind", "detail"}``,
each fault alone in its chunk. (Logs written before this encoding carry one JSON message per
cycle, ``json``/``jsonschema``; :mod:`epneu_rt.record.reader` reads both.)

The encoding is one object (:class:`~epneu_rt.record.cdr.CycleEncoding`: schema name,
encoding and data, message encoding, ``encode(rows)``); functions in :data:`BATCH_HOOKS`
are handed ``(log_times_ns, messages)`` of every batch written, the same message bytes the
file gets. The live view (:mod:`epneu_rt.record.live`, off unless configured) gets the file's
two channels registered from the same encoding and each batch's message bytes with their log
times after the file got them (faults too), and the rows for its status.

Metadata records (in every file): ``"recording"`` (``run_id``, ``start_unix_ns`` = wall clock
at :meth:`Recorder.start`, ``first_file``, ``fields``, ..., ``segment``); each entry of the
recorder's ``metadata`` (e.g. ``"config"``, ``"design"``), every value JSON-encoded; and, once
the first row is recorded, ``"clock"`` with ``t0_unix_ns`` = wall-clock time of loop time
``t = 0``, so absolute time = ``t0_unix_ns + t*1e9``.

Crash safety: schemas, channels and metadata come first, outside chunks, so a file killed
before its first chunk ended still declares its channels. A chunk ends when it exceeds
``chunk_size`` bytes and in any case at least every :data:`FLUSH_PERIOD_S` (0.25 s) of wall
time and every 0.25 s of log time; the file is flushed to the kernel at each chunk end. A
fault message is a chunk of its own. After a SIGKILL of the whole process group the file holds
everything up to the last ended chunk and :func:`~epneu_rt.record.reader.read_cycles` reads it
with ``truncated=True``. (No fsync: a power cut can lose what the kernel had not written back.)

Failures (issue 13): after each chunk end the rows of the rest of that step are ended in a
chunk of their own, so the file always holds exactly the messages counted as ``durable`` (the
ring header's ``_DURABLE``, the end line's ``written``). A write that fails (ENOSPC, EIO, ...)
publishes ``STATE_ERROR`` and its errno in the ring header at once (the loop's
:meth:`Recorder.check <epneu_rt.record.recorder.Recorder.check>` sees it within its check period),
then the writer *abandons* the current file: closed without a footer and truncated back to
its last flush (a footer after a half-written chunk would read as damage), so the reader reads
it as truncated with exactly ``written`` rows; the writer then exits.

Rotation: ``rotate_mb`` (MB of 10^6 bytes, checked at chunk ends) and/or ``rotate_s`` (seconds
of log time, split exactly at ``t_first + k*rotate_s``) start a new file, ``run.mcap``, then
``run.001.mcap``, ... (:func:`~epneu_rt.record.naming.rotated_name`), each a complete MCAP file
with the schemas, channels and all metadata.

Measured (2-vCPU VM shared with other jobs; figures and commands in docs/benchmarks.md):
1.2-1.7 us of CPU per row at zstd level 3, a fast run's (zstd about half of it; 2.9 us per row
in a fast run under load; a realtime run's level 15 adds ~10 us a row, ~1 % of a core at 1 kHz),
against 11.7 us per row for the former JSON writer (``%.12g`` formatting and
``mcap.writer.Writer.add_message`` per row), which made fast runs writer-bound;
``mcap``'s ``Writer`` alone costs ~9 us per message. SIGKILL of the whole process group:
0.02-0.1 s of data lost at ~1 kHz, ~0.01 s at 15 kHz (``tests/test_recording.py`` prints it).
"""
from __future__ import annotations

import json
import logging
import math
import os
import select
import signal
import sys
import time
from typing import Callable, Sequence

import numpy as np

from ..realtime import RealtimeSetup
from . import live as _live
from .cdr import CycleEncoding
from .fields import CYCLE_FIELDS, CYCLE_TOPIC, FAULT_TOPIC
from .mcapfile import FAST_ZSTD_LEVEL, McapFile
from .frames import read_config_frame, split_fault_frames
from .naming import rotated_name
from .ring import STATE_ERROR, STATE_FINISHED, STATE_RUNNING, RingReader

try:
    import zstandard  # noqa: F401  (zstd chunks need it)
    COMPRESSION = "zstd"
except ImportError:  # pragma: no cover
    COMPRESSION = ""

__all__ = ["main", "cycle_schema", "FAULT_SCHEMA", "FLUSH_PERIOD_S", "BATCH_HOOKS"]

#: a chunk ends (and the file is flushed) at least this often, in wall time and in log time
FLUSH_PERIOD_S = 0.25
#: called with ``(log_times_ns, messages)`` after each batch of cycle messages is handed to the
#: file (``messages``: the :class:`~epneu_rt.record.cdr.CycleEncoding` structured array;
#: ``CycleEncoding.message_bytes(messages)`` gives one ``bytes`` each). A hook that raises is
#: dropped with a warning; it never stops the file.
BATCH_HOOKS: list[Callable[[np.ndarray, np.ndarray], None]] = []
#: seconds between checks that the loop process is still our parent
_PPID_CHECK_S = 0.2
#: the writer waits IDLE_WAIT_S for stdin (a fault frame, EOF) between looks at the ring unless
#: its last look took at least BEHIND_ROWS rows (then it looks again at once). In fast mode the
#: loop hands over ~130 rows a millisecond: taking them in batches of a few hundred costs less
#: per row, and a writer that spins on the ring slows the loop's CPU (a shared core or
#: hyperthread, the ring's cache lines). In real time (1 row/ms) it is the same 2 ms wait.
IDLE_WAIT_S = 0.002
BEHIND_ROWS = 1024


def cycle_schema(fields: Sequence[tuple[str, str, str]] = CYCLE_FIELDS) -> dict:
    """The JSON Schema of the former JSON cycle message (one property per field), as logs
    written before the binary encoding carry it; today's cycle schema is
    :func:`epneu_rt.record.cdr.definition`."""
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


class _Writer:
    """The writer process's state: the encoding, MCAP files, rotation, counters."""

    def __init__(self, frame: dict, ring: RingReader):
        # ``frame``: the recorder's start frame (Recorder.start: the file, the ring, the writer's
        # options, the metadata as JSON strings), not the configuration, which it never sees
        self.frame = frame
        self.ring = ring
        self.fields = [tuple(f) for f in frame["fields"]]
        self.row_names = tuple(f[0] for f in self.fields)
        self.enc = CycleEncoding()
        if set(self.enc.names) != set(self.row_names):
            raise ValueError("the cycle message's fields (stored and derived) differ from the ring's")
        self.path = frame["path"]
        self.chunk_size = frame["chunk_size"]
        self.rotate_bytes = frame["rotate_mb"] * 1e6
        self.rotate_s = frame["rotate_s"]
        self.zstd_level = frame.get("zstd_level", FAST_ZSTD_LEVEL)
        self.recording = dict(frame["recording"], writer=__name__,
                              encoding=f"{self.enc.schema_encoding}/{self.enc.message_encoding}",
                              zstd_level=self.zstd_level)
        # rows handed to the file at a time: about one chunk (chunk ends, rotation and the
        # log-time flush are looked at between two of them)
        self.step = max(1, self.chunk_size // (31 + self.enc.size))
        self.hooks = BATCH_HOOKS
        self.seq = 0
        self.messages = 0
        self.faults = 0
        self.files: list[str] = []
        self.fh = None
        self.mcap: McapFile | None = None
        self.file_messages = 0
        self.file_t0 = None            # log time (s) at which the current file's segment began
        self.t0_unix_ns = None
        self.last_flush_wall = time.monotonic()
        self.last_flush_t = None
        self.last_t = None
        self.error = None
        # the live view and the status line (epneu_rt/record/live.py); off unless asked
        self.live = _live.from_config(frame)
        self.live_cycle = self.live_fault = None      # their log functions, when serving
        # what a failure leaves readable: the cycle messages before the last explicit flush
        # (all of them in complete chunks) and the file position after it
        self.durable = 0
        self.durable_pos = 0

    # -- files ------------------------------------------------------------------------
    def open_next(self) -> None:
        self.finish()
        idx = len(self.files)
        path = rotated_name(self.path, idx)
        fh = open(path, "wb")
        # the file is the current one from here on: a failure below abandons this file
        self.fh, self.durable_pos = fh, 0
        self.files.append(path)
        w = McapFile(fh, chunk_size=self.chunk_size, compression=COMPRESSION, library="epneu-rt",
                     level=self.zstd_level)
        # ids 1 and 2, in this order
        enc = self.enc
        fault_schema = json.dumps(FAULT_SCHEMA).encode()
        w.register_schema(enc.schema_name, enc.schema_encoding, enc.schema_data)
        w.register_schema("epneu_rt.Fault", "jsonschema", fault_schema)
        w.register_channel(CYCLE_TOPIC, enc.message_encoding, 1)
        w.register_channel(FAULT_TOPIC, "json", 2)
        # the live view's channels are the file's (same schema, encodings and bytes); advertised
        # once (a rotated file registers the same ones again)
        self.live_cycle = self.live.channel(CYCLE_TOPIC, enc.schema_name, enc.schema_encoding,
                                            enc.schema_data, enc.message_encoding)
        self.live_fault = self.live.channel(FAULT_TOPIC, "epneu_rt.Fault", "jsonschema", fault_schema, "json")
        rec = dict(self.recording, segment=idx)
        w.add_metadata("recording", {k: json.dumps(v) for k, v in rec.items()})
        for name, value in self.frame["metadata"].items():
            w.add_metadata(name, value)
        if self.t0_unix_ns is not None:
            w.add_metadata("clock", self._clock())
        fh.flush()
        self.mcap = w
        self.file_messages = 0
        self._durable()
        self.ring.publish(files=len(self.files))

    def finish(self) -> None:
        """Summary and footer of the current file, if any."""
        if self.mcap is not None:
            self.mcap.finish()
            self.fh.close()
            self.mcap = self.fh = None
            self.durable = self.messages        # the finished file holds them all
            self.ring.publish(durable=self.durable)

    def _clock(self) -> dict:
        return {"t0_unix_ns": json.dumps(self.t0_unix_ns),
                "source": json.dumps("wall clock at the first record() minus its t")}

    def maybe_clock(self) -> None:
        if self.t0_unix_ns is None:
            t0 = self.ring.t0_unix_ns()
            if t0 is not None:
                self.t0_unix_ns = t0
                self.mcap.add_metadata("clock", self._clock())

    def flush(self) -> None:
        """End the chunk in progress (if any) and hand the file to the kernel."""
        self.mcap.flush()
        self._chunk_ended()
        if self.mcap is not None and self.fh is not None:
            self._durable()

    def _durable(self) -> None:
        """Every message so far is in the kernel's hands (the caller flushed the file)."""
        self.durable = self.messages
        self.durable_pos = self.fh.tell()
        self.ring.publish(durable=self.durable)

    # -- failures ---------------------------------------------------------------------
    def fail(self, exc: BaseException) -> None:
        """Note the first failure and tell the loop at once (ring header: state, errno)."""
        if self.error is None:
            self.error = f"{type(exc).__name__}: {exc}"
            err = exc.errno if isinstance(exc, OSError) and isinstance(exc.errno, int) else 0
            self.ring.publish(errno=max(0, err), state=STATE_ERROR)

    def abandon(self) -> None:
        """After a failure: leave the current file as a clean cut after its last explicit flush
        (no footer: the reader reads it as truncated, every complete chunk kept), so that what
        the file holds is exactly ``durable`` cycle messages. Writing a footer after a partly
        written chunk would make the file read as damaged. A file with nothing yet is removed."""
        fh, self.fh, self.mcap = self.fh, None, None
        if fh is None or not self.files:
            return
        path = self.files[-1]
        try:
            fh.close()              # its buffer's flush may fail again (ENOSPC): the data is dropped
        except OSError:
            pass
        try:
            if self.durable_pos > 0:
                os.truncate(path, self.durable_pos)   # frees space: works on a full disk
            else:
                os.unlink(path)
                self.files.pop()
                self.ring.publish(files=len(self.files))
        except OSError:
            pass

    def _chunk_ended(self) -> None:
        self.fh.flush()
        self.last_flush_wall = time.monotonic()
        self.last_flush_t = self.last_t
        if self.rotate_bytes > 0 and self.file_messages and self.fh.tell() >= self.rotate_bytes:
            self.open_next()

    # -- rows -------------------------------------------------------------------------
    def write_rows(self, rows: np.ndarray) -> None:
        """``rows``: float64 ``(k, nfields)``, oldest first."""
        if not isinstance(rows, np.ndarray):
            rows = np.asarray(rows, dtype=np.float64).reshape(-1, len(self.fields))
        # time rotation: split where t crosses the segment boundary
        while len(rows):
            if self.file_t0 is None:
                self.file_t0 = float(rows[0, 0])
            cut = len(rows)
            if self.rotate_s > 0:
                limit = self.file_t0 + self.rotate_s
                if rows[-1, 0] >= limit:
                    cut = int(np.argmax(rows[:, 0] >= limit))
            if cut:
                self._write_part(rows[:cut])
            if cut == len(rows):
                return
            rows = rows[cut:]
            self.file_t0 += self.rotate_s * max(1, math.floor((rows[0, 0] - self.file_t0) / self.rotate_s))
            self.open_next()

    def _write_part(self, rows: np.ndarray) -> None:
        msgs = self.enc.encode(rows, self.row_names)
        t = rows[:, 0]
        # ns of loop time, rounded; negative (and NaN) clamp to 0
        ns = np.where(t > 0, t * 1e9 + 0.5, 0.0).astype(np.uint64)
        n = len(rows)
        seqs = ((np.arange(1, n + 1, dtype=np.uint64) + np.uint64(self.seq)) & np.uint64(0xFFFFFFFF)).astype(np.uint32)
        self.seq += n
        step = self.step
        size = self.enc.size
        i = 0
        while i < n:
            mcap = self.mcap
            # never past the chunk in progress's end: when add_batch ends a chunk, no message
            # of this batch is left in the next one, so after every chunk end the file holds
            # every message so far and a failure or a kill leaves exactly ``durable`` messages
            k = min(n - i, step, mcap.room(size))
            ended = mcap.chunks_ended
            mcap.add_batch(1, ns[i:i + k], msgs[i:i + k], seqs[i:i + k])
            self.messages += k
            self.file_messages += k
            self.last_t = float(t[i + k - 1])
            if self.last_flush_t is None:
                self.last_flush_t = float(t[i])
            i += k
            if mcap.chunks_ended != ended:      # a chunk ended (chunk_size reached)
                self._chunk_ended()
                self._durable()
            elif self.last_t - self.last_flush_t >= FLUSH_PERIOD_S:
                self.flush()
        self._publish(ns, msgs)

    def _publish(self, ns: np.ndarray, msgs: np.ndarray) -> None:
        if self.live_cycle is not None:
            self.live.publish(self.live_cycle, self.enc.message_bytes(msgs), ns.tolist())
        for hook in list(self.hooks):
            try:
                hook(ns, msgs)
            except Exception as exc:  # a live view must never cost the file its rows
                logging.getLogger(__name__).warning("batch hook %r failed and is removed: %s", hook, exc)
                self.hooks.remove(hook)

    def fault(self, ns: int, payload: bytes) -> None:
        self.seq += 1
        self.mcap.flush()                  # alone in its chunk: the cycle chunks stay uniform
        self.mcap.add_message(2, ns, payload, ns, self.seq & 0xFFFFFFFF)
        self.faults += 1
        self.flush()
        self.live.publish(self.live_fault, (payload,), (ns,))
        self.live.fault(payload)

    def poll_ring(self) -> int:
        done = 0
        for rows in self.ring.take_arrays():
            self.write_rows(rows)
            self.live.rows(rows)
            done += len(rows)
        if done:
            self.ring.publish(messages=self.messages)
        return done


def _realtime(frame: dict) -> None:
    prio = int(frame.get("writer_priority", 0))
    parent = set(frame["parent_cpus"])
    allcpus = set(range(os.cpu_count() or 1))
    other = allcpus - parent
    # only a loop pinned to a subset frees CPUs for the writer
    cpus = other if parent and other and parent != allcpus else None
    RealtimeSetup(priority=max(0, prio), cpus=cpus).apply()
    if prio <= 0:
        # RealtimeSetup only raises priority; a writer forked from a SCHED_FIFO parent
        # (chrt) would otherwise compete with the loop at the loop's priority
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass


def main() -> None:  # pragma: no cover - runs in the writer process (tested end to end)
    # the daemon's stop signals are the daemon's (a terminal's Ctrl-C, Ctrl-\ and hang-up reach
    # the whole process group): the writer ends when the daemon says so or its pipe closes
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(sig, signal.SIG_IGN)
    # RealtimeSetup's warnings (a refused SCHED_FIFO) reach the loop's stderr, named
    logging.basicConfig(format="epneu-rt record writer: %(message)s")
    stdin = sys.stdin.buffer.fileno()
    stdout = sys.stdout.buffer
    frame, buf = read_config_frame(stdin)
    if frame is None:
        return
    _realtime(frame)
    w = None
    try:
        ring = RingReader(frame["fd"], frame["size"], frame["queue_size"], len(frame["fields"]))
        w = _Writer(frame, ring)
        w.open_next()
    except Exception as exc:
        if w is not None:
            w.abandon()         # no half-written file left behind (a full disk at start)
        stdout.write(f"ERROR {type(exc).__name__}: {exc}\n".encode())
        stdout.flush()
        return
    ring.publish(state=STATE_RUNNING)
    stdout.write(b"READY" + (b" " + w.live.url.encode() if w.live.url else b"") + b"\n")
    stdout.flush()
    ppid = frame["ppid"]
    eof = False
    last_ppid_check = time.monotonic()
    try:
        while True:
            got = w.poll_ring()
            w.maybe_clock()
            w.live.tick()
            now = time.monotonic()
            if now - w.last_flush_wall >= FLUSH_PERIOD_S:
                w.flush()
            if now - last_ppid_check > _PPID_CHECK_S:
                last_ppid_check = now
                if os.getppid() != ppid:
                    eof = True
            if eof:
                if w.poll_ring() == 0:
                    break
                continue
            r, _, _ = select.select([stdin], [], [], 0 if got >= BEHIND_ROWS else IDLE_WAIT_S)
            if r:
                chunk = os.read(stdin, 1 << 16)
                if not chunk:
                    eof = True
                frames, buf = split_fault_frames(buf + chunk)
                for ns, payload in frames:
                    w.poll_ring()          # rows queued before the fault first
                    w.fault(ns, payload)
                    ring.publish(faults=w.faults)
        w.maybe_clock()
    except Exception as exc:
        w.fail(exc)     # e.g. ENOSPC: the loop sees it in the ring header at once
    if w.error is None:
        try:
            w.finish()
            w.durable = w.messages
            ring.publish(durable=w.durable, state=STATE_FINISHED)
        except Exception as exc:
            w.fail(exc)
    if w.error is not None:
        w.abandon()
    # "messages": rows encoded; "written": rows the file(s) hold (= messages unless it failed)
    ring.publish(messages=w.messages, faults=w.faults, durable=w.durable)
    try:
        stdout.write((json.dumps({"messages": w.messages, "written": w.durable, "fault_messages": w.faults,
                                  "peak_queue": ring.peak, "files": w.files, "error": w.error}) + "\n").encode())
        stdout.flush()
    except OSError:
        pass
    # the file is complete and reported: now the live view (a client that stopped reading can
    # hold the server's stop for long; then the process ends without waiting for it)
    if not w.live.close():
        os._exit(0)

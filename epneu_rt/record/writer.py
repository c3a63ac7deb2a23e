"""The MCAP writer process: drains the shared-memory ring (:mod:`epneu_rt.record.ring`),
JSON-encodes the rows and writes them through ``mcap.writer.Writer``.

Started by :meth:`Recorder.start <epneu_rt.record.ring.Recorder.start>` as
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
fully indexed MCAP written by ``mcap``'s own ``Writer`` (summary with schemas, channels,
statistics, chunk and metadata indexes). Header library ``epneu-rt``.

Channel :data:`~epneu_rt.record.fields.CYCLE_TOPIC`: message encoding ``json``, schema
encoding ``jsonschema`` (:func:`cycle_schema`: an object with one property per
:data:`~epneu_rt.record.fields.CYCLE_FIELDS` entry), so Foxglove can plot every field.
``log_time`` = ``publish_time`` = the row's ``t`` in ns (loop time from 0; negative clamps to
0); ``sequence`` counts the messages of both channels. Floats are written with
:data:`FLOAT_DIGITS` (12) significant digits (``%.12g``: 3x faster than round-trip ``repr``;
relative error <= 5e-13); integer fields (``seq``, ``flags``) exactly. NaN/inf are written as
``null`` (read back as NaN). Channel :data:`~epneu_rt.record.fields.FAULT_TOPIC`:
json/jsonschema, ``{"t", "kind", "detail"}``.

Metadata records (in every file): ``"recording"`` (``run_id``, ``start_unix_ns`` = wall clock
at :meth:`Recorder.start`, ``first_file``, ``fields``, ..., ``segment``); each entry of the
recorder's ``metadata`` (e.g. ``"config"``, ``"design"``), every value JSON-encoded; and, once
the first row is recorded, ``"clock"`` with ``t0_unix_ns`` = wall-clock time of loop time
``t = 0``, so absolute time = ``t0_unix_ns + t*1e9``.

Crash safety: the ``Writer`` puts the schemas and channels into the first chunk, so a file
killed before its first chunk ended holds only the metadata. A chunk ends when it exceeds
``chunk_size`` bytes (the ``Writer`` ends it; seen here as the file position moving) and
in any case at least every :data:`FLUSH_PERIOD_S` (0.25 s) of wall time and every 0.25 s of
log time (``Writer.flush()``); the file is flushed to the kernel at each chunk end. Fault
messages end a chunk at once. After a SIGKILL of the whole process group the file holds
everything up to the last ended chunk and :func:`~epneu_rt.record.reader.read_cycles` reads it
with ``truncated=True``. (No fsync: a power cut can lose what the kernel had not written back.)

Failures (issue 13): after each chunk end the rows of the rest of that step are ended in a
chunk of their own, so the file always holds exactly the messages counted as ``durable`` (the
ring header's ``_DURABLE``, the end line's ``written``). A write that fails (ENOSPC, EIO, ...)
publishes ``STATE_ERROR`` and its errno in the ring header at once (the loop's
:meth:`Recorder.check <epneu_rt.record.ring.Recorder.check>` sees it within its check period),
then the writer *abandons* the current file: closed without a footer and truncated back to
its last flush (a footer after a half-written chunk would read as damage), so the reader reads
it as truncated with exactly ``written`` rows; the writer then exits.

Rotation: ``rotate_mb`` (MB of 10^6 bytes, checked at chunk ends) and/or ``rotate_s`` (seconds
of log time, split exactly at ``t_first + k*rotate_s``) start a new file, ``run.mcap``, then
``run.001.mcap``, ... (:func:`~epneu_rt.record.ring.rotated_name`), each a complete MCAP file
with the schemas, channels and all metadata.

Measured (2-vCPU Xeon VM shared with other jobs, load 4-6, Python 3.11, mcap 1.6, 64 KiB zstd
chunks): ``Writer.add_message`` p50 2.8 us, mean 5.7 us with the chunk ends; a chunk end p50
0.34 ms (max 2.3 ms), of which ~0.22 ms is zstd level 3 (``zstandard.compress``; the former
hand-written writer used level 1, ~0.14 ms); ``%.12g`` formatting 6.5-11 us a row. Writer
throughput 25-40 k rows/s with the producer flat out on the other core (the former writer:
40-80 k rows/s on the same machine); at 1 kHz the writer uses ~5 % of a core (former: ~4 %).
SIGKILL of the whole process group: 0.02-0.1 s of data lost at ~1 kHz, ~0.01 s at 15 kHz.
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
from typing import Sequence

from mcap.writer import CompressionType, Writer

from ..realtime import RealtimeSetup
from . import live as _live
from .fields import CYCLE_FIELDS, CYCLE_TOPIC, FAULT_TOPIC
from .ring import (STATE_ERROR, STATE_FINISHED, STATE_RUNNING, RingReader, read_config_frame,
                   rotated_name, split_fault_frames)

try:
    import zstandard  # noqa: F401  (the Writer's zstd chunks need it)
    COMPRESSION = CompressionType.ZSTD
except ImportError:  # pragma: no cover
    COMPRESSION = CompressionType.NONE

__all__ = ["main", "cycle_schema", "FAULT_SCHEMA", "FLUSH_PERIOD_S", "FLOAT_DIGITS"]

#: a chunk ends (and the file is flushed) at least this often, in wall time and in log time
FLUSH_PERIOD_S = 0.25
#: significant digits of floats in the JSON messages
FLOAT_DIGITS = 12
#: seconds between checks that the loop process is still our parent
_PPID_CHECK_S = 0.2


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


class _Encoder:
    """Row tuple -> JSON message bytes, one precompiled ``%`` format for the common case."""

    def __init__(self, fields: Sequence[tuple[str, str, str]]):
        self.names = [f[0] for f in fields]
        if any("nan" in nm or "inf" in nm for nm in self.names):
            raise ValueError("field names must not contain 'nan' or 'inf' (NaN detection)")
        self.int_cols = {i for i, f in enumerate(fields) if f[1] == "integer"}
        parts = ['"%s":%s' % (name, "%d" if i in self.int_cols else "%%.%dg" % FLOAT_DIGITS)
                 for i, name in enumerate(self.names)]
        self.fmt = ("{" + ",".join(parts) + "}").encode()

    def encode(self, r: tuple) -> bytes:
        try:
            d = self.fmt % r
        except (ValueError, OverflowError):     # %d of NaN/inf
            return self.slow(r)
        if b"nan" in d or b"inf" in d:           # field names contain neither (checked)
            return self.slow(r)
        return d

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


class _Writer:
    """The writer process's state: MCAP files (through mcap's Writer), rotation, counters."""

    def __init__(self, cfg: dict, ring: RingReader):
        self.cfg = cfg
        self.ring = ring
        self.fields = [tuple(f) for f in cfg["fields"]]
        self.enc = _Encoder(self.fields)
        self.path = cfg["path"]
        self.chunk_size = cfg["chunk_size"]
        self.rotate_bytes = cfg["rotate_mb"] * 1e6
        self.rotate_s = cfg["rotate_s"]
        self.recording = dict(cfg["recording"], float_digits=FLOAT_DIGITS, writer=__name__)
        # rows encoded between two looks at the file position (~one chunk of messages)
        self.step = max(1, self.chunk_size // 400)
        self.seq = 0
        self.messages = 0
        self.faults = 0
        self.files: list[str] = []
        self.fh = None
        self.mcap: Writer | None = None
        self.file_messages = 0
        self.file_t0 = None            # log time (s) at which the current file's segment began
        self.t0_unix_ns = None
        self.last_flush_wall = time.monotonic()
        self.last_flush_t = None
        self.last_t = None
        self.error = None
        # the live view and the status line (epneu_rt/record/live.py); off unless asked
        self.live = _live.from_config(cfg)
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
        w = self.live.tap(Writer(fh, chunk_size=self.chunk_size, compression=COMPRESSION))
        w.start(profile="", library="epneu-rt")
        # ids 1 and 2, in this order (the Writer numbers them from 1)
        w.register_schema("epneu_rt.Cycle", "jsonschema", json.dumps(cycle_schema(self.fields)).encode())
        w.register_schema("epneu_rt.Fault", "jsonschema", json.dumps(FAULT_SCHEMA).encode())
        w.register_channel(CYCLE_TOPIC, "json", 1)
        w.register_channel(FAULT_TOPIC, "json", 2)
        rec = dict(self.recording, segment=idx)
        w.add_metadata("recording", {k: json.dumps(v) for k, v in rec.items()})
        for name, value in self.cfg["metadata"].items():
            w.add_metadata(name, value)
        if self.t0_unix_ns is not None:
            w.add_metadata("clock", self._clock())
        fh.flush()
        self.mcap = w
        self.file_messages = 0
        self._durable()
        self.ring.publish(files=len(self.files))

    def finish(self) -> None:
        """Summary and footer of the current file, if any (the Writer leaves our file open)."""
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
        encode = self.enc.encode
        step = self.step
        for i in range(0, len(rows), step):
            part = rows[i:i + step]
            fh = self.fh
            pos = fh.tell()
            add = self.mcap.add_message
            seq = self.seq
            for r in part:
                t = r[0]
                ns = int(t * 1e9 + 0.5) if t > 0 else 0
                seq += 1
                add(1, ns, encode(r), ns, seq & 0xFFFFFFFF)
            self.seq = seq
            self.messages += len(part)
            self.file_messages += len(part)
            self.last_t = part[-1][0]
            if self.last_flush_t is None:
                self.last_flush_t = part[0][0]
            if fh.tell() != pos:        # the Writer ended a chunk (chunk_size reached)
                # end the rest of the step's rows too: after every chunk end the file holds every
                # message so far, so a failure or a kill leaves exactly ``durable`` messages
                self.flush()
            elif self.last_t - self.last_flush_t >= FLUSH_PERIOD_S:
                self.flush()

    def fault(self, ns: int, payload: bytes) -> None:
        self.seq += 1
        self.mcap.add_message(2, ns, payload, ns, self.seq & 0xFFFFFFFF)
        self.faults += 1
        self.flush()
        self.live.fault(payload)

    def poll_ring(self) -> int:
        done = 0
        for rows in self.ring.take():
            self.write_rows(rows)
            self.live.rows(rows)
            done += len(rows)
        if done:
            self.ring.publish(messages=self.messages)
        return done


def _realtime(cfg: dict) -> None:
    prio = int(cfg.get("writer_priority", 0))
    parent = set(cfg["parent_cpus"])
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
    cfg, buf = read_config_frame(stdin)
    if cfg is None:
        return
    _realtime(cfg)
    w = None
    try:
        ring = RingReader(cfg["fd"], cfg["size"], cfg["queue_size"], len(cfg["fields"]))
        w = _Writer(cfg, ring)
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
    ppid = cfg["ppid"]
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
            r, _, _ = select.select([stdin], [], [], 0 if got else 0.002)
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

"""The loop side of the recording: :class:`Recorder`, which owns the shared-memory ring
(:mod:`epneu_rt.record.ring`) and the MCAP writer process (:mod:`epneu_rt.record.writer`),
talking to it through the ring's header and the pipe frames (:mod:`epneu_rt.record.frames`).

Hot path
--------
The loop hands each row to :attr:`Recorder.sink`, a
:class:`~epneu_rt.record.producer.RingProducer` (compiled with the hot path): ``put(t, seq,
..., wakeup_us)`` stores the row's 21 values as float64 into a fixed slot of a shared-memory
ring (an anonymous ``memfd``/temporary-file ``mmap``) and bumps a head counter.
:meth:`Recorder.record` takes the same row as a tuple. Neither does file I/O, formats a
string, takes a lock or blocks: when the ring is full the row is dropped and counted
(``stats()["dropped"]``); in simulated time (``block_when_full``) it waits for the writer first.

The writer process
------------------
The loop starts ``python -c "from epneu_rt.record.writer import main; main()"`` (not
``fork``: safe with threads, no GIL shared with the loop), passing the ring's fd, then sends
the config frame on its stdin.

Failures
--------
:meth:`Recorder.check` (the loop's slow path, every ~0.1 s) tells a failed writer (its own
report in the header: ENOSPC, EIO ...), a dead one (``waitpid``) and a stuck one (ring full,
tail still for :data:`STUCK_S`) from a working one, once; from then on ``record()`` only counts.
The counts add up: ``rows`` (every row handed over) = ``written`` (rows the log file(s) hold)
+ ``dropped`` (no room in the ring while the writer was working) + ``lost`` (handed over but
not in the log because the writer failed: the ring's contents, the rows after the failure).
"""
from __future__ import annotations

import errno as _errno
import json
import math
import mmap
import os
import select
import struct
import subprocess
import sys
import tempfile
import time
import uuid

from ..errors import EpneuError
from .fields import CYCLE_FIELDS, FIELD_NAMES
from .frames import config_frame, fault_frame
from .jsondata import jsonable
from .mcapfile import FAST_ZSTD_LEVEL, REALTIME_ZSTD_LEVEL
from .naming import rotated_name
from .ring import (_DURABLE, _ERRNO, _FAULTS, _HEAD, _MSGS, _NFILES, _PEAK, _STATE, _TAIL, _U64,
                   STATE_ERROR, ring_bytes)

__all__ = ["Recorder", "RecordingError", "STUCK_S"]

#: a writer that takes no row for this long while the ring is full is stuck (a recording failure)
STUCK_S = 1.0

WRITER_COMMAND = "from epneu_rt.record.writer import main; main()"


#: how long the recorder waits for its writer process to report ready, s
WRITER_START_TIMEOUT_S = 120.0

class RecordingError(EpneuError, OSError):
    """The recorder could not start or the writer process failed."""


class Recorder:
    """Records cycle rows to MCAP through a writer process. See the module docstring."""

    #: the loop records one more row after its last cycle, the final safe write (FLAG_SAFE_STOP)
    stop_row = True

    def __init__(self, path: str, *, metadata: dict[str, dict], queue_size: int = 8192,
                 chunk_size: int = 65536, rotate_mb: float = 0.0, rotate_s: float = 0.0,
                 block_when_full: bool = False, writer_priority: int = 0,
                 live: dict | None = None, status_line: bool = False):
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
        # the writer process also serves the live view ({"bind", "port"}) and/or prints the
        # terminal's status line (epneu_rt/record/live.py); live_url once it serves
        self.live = dict(live) if live else None
        self.status_line = bool(status_line)
        self.live_url: str | None = None
        self.nfields = len(FIELD_NAMES)
        self._row = struct.Struct("<%dd" % self.nfields)
        self._proc: subprocess.Popen | None = None
        self._mm: mmap.mmap | None = None
        self._closed = False
        self._final: dict | None = None
        self.writer_pid: int | None = None
        #: the first recording failure seen: {"reason", "unix"} (None while the recording is whole)
        self.failure: dict | None = None
        self._dropped_at_failure = 0
        #: the loop's end of the ring (a RingProducer, epneu_rt/record/producer.py), once started
        self.sink = None
        self._tail_seen = -1
        self._tail_since = 0.0
        self._stuck = None          # set by the blocking record() when it gave up waiting

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        """Start the writer process; returns once it has opened the file (raises otherwise)."""
        if self._proc is not None:
            raise RecordingError("recorder already started")
        size = ring_bytes(self.queue_size, self.nfields)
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
            # the writer imports this same source tree, installed or not
            src_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            env = dict(os.environ)
            env["PYTHONPATH"] = src_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            try:
                parent_cpus = sorted(os.sched_getaffinity(0))
            except (AttributeError, OSError):  # pragma: no cover
                parent_cpus = []
            config = {
                "fd": fd, "size": size, "path": os.path.abspath(self.path),
                "queue_size": self.queue_size, "chunk_size": self.chunk_size,
                "rotate_mb": self.rotate_mb, "rotate_s": self.rotate_s,
                # a fast run's writer must keep up with the loop; a realtime one has time to spare
                "zstd_level": FAST_ZSTD_LEVEL if self.block_when_full else REALTIME_ZSTD_LEVEL,
                "fields": [list(f) for f in CYCLE_FIELDS], "ppid": os.getpid(),
                "parent_cpus": parent_cpus, "writer_priority": self.writer_priority,
                "live": self.live, "status_line": self.status_line,
                # encoded here, once: the writer stores the strings as they are
                "metadata": {name: {str(k): json.dumps(jsonable(v)) for k, v in value.items()}
                             for name, value in self.metadata.items()},
                # the writer adds its own entries (float_digits, writer) and the segment number
                "recording": {"run_id": uuid.uuid4().hex, "start_unix_ns": time.time_ns(),
                              "first_file": os.path.basename(self.path),
                              "fields": list(FIELD_NAMES), "queue_size": self.queue_size,
                              "chunk_size": self.chunk_size, "rotate_mb": self.rotate_mb,
                              "rotate_s": self.rotate_s},
            }
            # cwd: `python -c` puts the working directory first on sys.path, so a writer
            # started in another checkout's folder would import that checkout's epneu_rt
            self._proc = subprocess.Popen(
                [sys.executable, "-c", WRITER_COMMAND],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,), env=env,
                close_fds=True, cwd=src_root)
        finally:
            os.close(fd)
        self.writer_pid = self._proc.pid
        try:
            self._proc.stdin.write(config_frame(config))
            self._proc.stdin.flush()
        except OSError:
            pass
        # A writer that fails says so or exits at once (EOF ends the wait); the wait only bounds
        # a slow start: its imports took 43 s in the HIL's emulated VM on a loaded host (docs/hil.md)
        line = self._read_line(timeout=WRITER_START_TIMEOUT_S)
        if not line.startswith(b"READY"):
            alive = self._proc.poll() is None
            self._proc.kill()
            self._proc.wait()
            msg = line.decode(errors="replace").strip() or (
                f"writer process not ready within {WRITER_START_TIMEOUT_S:.0f} s" if alive else "writer process exited")
            raise RecordingError(f"recorder: cannot record to {self.path}: {msg}")
        self.live_url = line[len(b"READY"):].decode(errors="replace").strip() or None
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
        from .producer import RingProducer   # compiled with the hot path: imported when a run records

        on_full = None
        if self.block_when_full:
            mm, proc, rec = self._mm, self._proc, self
            sleep = time.sleep
            monotonic = time.monotonic
            unpack_u64 = _U64.unpack_from
            q = self.queue_size

            def on_full(head):
                # simulated time (fast mode): wait for the writer instead of dropping, unless it
                # died or took nothing for STUCK_S (then the row is dropped; check() reports it)
                since = seen = None
                while True:
                    tail = unpack_u64(mm, _TAIL)[0]
                    if head - tail < q or proc.poll() is not None or rec._stuck is not None:
                        return tail
                    if since is None or tail != seen:
                        since, seen = monotonic(), tail
                    elif monotonic() - since >= STUCK_S:
                        rec._stuck = f"the writer is stuck: it took no row for {STUCK_S:g} s with the ring full"
                        return tail
                    sleep(0.0005)

        self.sink = RingProducer(self._mm, self.queue_size, self.nfields, on_full)
        self.record = self.sink.record    # instance attribute: no bound-method creation per call

    # -- failures (the loop's slow path) ---------------------------------------------
    def check(self) -> str | None:
        """Has the recording failed since the last call? -> the reason, once; else None.

        For the loop's slow path (every ~0.1 s, not per cycle): reads the ring header (the
        writer publishes its own failure there at once: state, errno), asks the kernel whether
        the writer process is alive (one ``waitpid(WNOHANG)``), and calls the writer stuck when
        the ring is full and its tail has not moved for :data:`STUCK_S`. On a failure the
        hot path is swapped for one that only counts the rows (``lost``)."""
        if self.failure is not None or self._proc is None or self._closed or self._mm is None:
            return None
        reason = self._probe()
        if reason is not None:
            self._fail(reason)
        return reason

    def _probe(self) -> str | None:
        mm = self._mm
        if _U64.unpack_from(mm, _STATE)[0] == STATE_ERROR:
            err = _U64.unpack_from(mm, _ERRNO)[0]
            if err:
                return (f"the writer failed: {_errno.errorcode.get(err, 'errno %d' % err)} "
                        f"({os.strerror(err)}) writing {self.path}")
            return f"the writer failed writing {self.path} (see record.error)"
        rc = self._proc.poll()
        if rc is not None:
            how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
            return f"the writer process {self._proc.pid} died ({how})"
        if self._stuck is not None:
            return self._stuck
        tail = _U64.unpack_from(mm, _TAIL)[0]
        head = _U64.unpack_from(mm, _HEAD)[0]
        now = time.monotonic()
        if tail != self._tail_seen or head - tail < self.queue_size:
            self._tail_seen, self._tail_since = tail, now
        elif now - self._tail_since >= STUCK_S:
            return (f"the writer process {self._proc.pid} is stuck: it took no row for "
                    f"{now - self._tail_since:.1f} s with the ring full")
        return None

    def _fail(self, reason: str) -> None:
        self.failure = {"reason": reason, "unix": time.time()}
        self._dropped_at_failure = self._sink_counts()[1]

        if self.sink is not None:
            self.sink.failed = True       # from now on the rows are only counted (lost)

    def record(self, row: tuple) -> None:
        """HOT PATH: queue one row (``len(row) == len(FIELD_NAMES)``, numbers; NaN allowed).

        Replaced by a closure in :meth:`start`; calling it before start is an error."""
        raise RecordingError("Recorder.record() called before start()")

    def record_fault(self, t: float, kind: str, detail: dict) -> None:
        """Write one fault message on FAULT_TOPIC (rare; formats JSON in the caller)."""
        if self._proc is None or self._closed or self.failure is not None:
            return
        payload = json.dumps(jsonable({"t": t, "kind": str(kind), "detail": detail or {}})).encode()
        ns = max(0, int(round(t * 1e9))) if isinstance(t, (int, float)) and math.isfinite(t) else 0
        try:
            self._proc.stdin.write(fault_frame(ns, payload))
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
            if self.failure is None and self._mm is not None:
                reason = self._probe()            # a failure in the last check period
                if reason is not None:
                    self._fail(reason)
            if self.failure is not None and "stuck" in self.failure["reason"]:
                self._proc.kill()                 # it would not drain: what it flushed stays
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
            if self.failure is None and extra.get("error"):
                # failed while finishing (the last chunk, the summary): the log is incomplete
                self.failure = {"reason": f"the writer failed finishing {self.path}: {extra['error']}",
                                "unix": time.time()}
                self._dropped_at_failure = self._sink_counts()[1]
        self._final = self.stats()
        if isinstance(extra.get("written"), int) and self._mm is not None:
            self._final["written"] = extra["written"]
        self._final.update({k: v for k, v in extra.items() if k in ("files", "error")})
        if self._final.get("error") is None and self.failure is not None:
            self._final["error"] = self.failure["reason"]
        self._final.setdefault("error", None)
        self._account(self._final)
        return dict(self._final)

    def _account(self, st: dict) -> None:
        """The counts add up: ``rows`` = ``written`` + ``dropped`` + ``lost``."""
        st["lost"] = max(0, st["rows"] - st["written"] - st["dropped"])
        st["messages"] = st["written"]

    def _sink_counts(self) -> tuple[int, int]:
        """(rows handed over, rows dropped because the ring was full), from the sink's counters:
        rows = written to the ring (head) + dropped + lost after a failure."""
        sink = self.sink
        return (0, 0) if sink is None else (sink.head + sink.dropped + sink.lost, sink.dropped)

    def stats(self) -> dict:
        """Counters so far (live while running)."""
        if self._final is not None:
            return dict(self._final)
        mm = self._mm
        rows, dropped = self._sink_counts()
        if mm is None:
            return {"path": self.path, "files": [], "messages": 0, "rows": 0, "written": 0, "dropped": dropped,
                    "lost": 0, "peak_queue": 0, "fault_messages": 0, "failure": None}
        nfiles = _U64.unpack_from(mm, _NFILES)[0]
        peak = _U64.unpack_from(mm, _PEAK)[0]
        if dropped:
            peak = self.queue_size
        st = {"path": self.path, "files": [rotated_name(self.path, i) for i in range(max(1, nfiles))],
              "messages": _U64.unpack_from(mm, _MSGS)[0],
              # every row the loop handed over, and where each went
              "rows": rows,
              "written": _U64.unpack_from(mm, _DURABLE)[0],
              "dropped": self._dropped_at_failure if self.failure is not None else dropped,
              "lost": 0,
              "peak_queue": peak, "fault_messages": _U64.unpack_from(mm, _FAULTS)[0],
              "failure": dict(self.failure) if self.failure is not None else None}
        if self.failure is not None:
            self._account(st)
        return st

    def __enter__(self) -> "Recorder":
        if self._proc is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

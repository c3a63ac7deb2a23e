"""The pipe protocol between the loop's process and the MCAP writer process
(:mod:`epneu_rt.record.writer`), beside the shared-memory ring (:mod:`epneu_rt.record.ring`).

* loop -> writer, on the writer's stdin: one config frame (u64 length + JSON, see
  :meth:`Recorder.start <epneu_rt.record.recorder.Recorder.start>`), then any number of fault
  frames (``b"F"`` + u64 log time ns + u64 length + JSON payload). EOF on stdin means: drain
  the ring and finish the files.
* writer -> loop, on its stdout: ``READY`` or ``ERROR <text>`` once the first file is open;
  at the end one JSON line (``messages``, ``written``, ``fault_messages``, ``peak_queue``,
  ``files``, ``error``).
"""
from __future__ import annotations

import json
import os
import struct

__all__ = ["config_frame", "read_config_frame", "fault_frame", "split_fault_frames"]

_U64 = struct.Struct("<Q")
_FAULT_HDR = struct.Struct("<cQQ")     # b"F", log time ns, payload length


def config_frame(cfg: dict) -> bytes:
    blob = json.dumps(cfg).encode()
    return _U64.pack(len(blob)) + blob


def read_config_frame(fd: int) -> tuple[dict | None, bytes]:
    """Writer side: block until the config frame is in; -> (config or None at EOF, rest)."""
    buf = b""
    while len(buf) < 8 or len(buf) < 8 + _U64.unpack_from(buf, 0)[0]:
        chunk = os.read(fd, 1 << 16)
        if not chunk:
            return None, b""
        buf += chunk
    n = _U64.unpack_from(buf, 0)[0]
    return json.loads(buf[8:8 + n]), buf[8 + n:]


def fault_frame(ns: int, payload: bytes) -> bytes:
    return _FAULT_HDR.pack(b"F", ns, len(payload)) + payload


def split_fault_frames(buf: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
    """Writer side: the complete fault frames at the start of ``buf``; -> (frames, rest)."""
    out = []
    n = _FAULT_HDR.size
    while len(buf) >= n and buf[:1] == b"F":
        _, ns, ln = _FAULT_HDR.unpack_from(buf, 0)
        if len(buf) < n + ln:
            break
        out.append((ns, buf[n:n + ln]))
        buf = buf[n + ln:]
    return out, buf

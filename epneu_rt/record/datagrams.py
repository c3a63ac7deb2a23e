"""The live view's wire format between a serving daemon's experiment writer
(:class:`~epneu_rt.record.forward.Forward`, the sender) and the daemon's live-view process
(:class:`~epneu_rt.record.bridge.Bridge`, the receiver): unix datagrams, both ends here.

A datagram is one kind byte, then:

* :data:`CYCLES` ``C``: u32 n, n x i64 log times (ns), n cycle messages of one size (the file's
  CDR bytes);
* :data:`FAULT` ``F``: i64 log time (ns), the fault message (the file's JSON bytes);
* :data:`RUN` ``R``: the run message, :data:`STATUS` ``S``: a status, :data:`LAST_STATUS`
  ``E``: the last status (the experiment's writer ends): JSON (NaN/inf as null).
"""
from __future__ import annotations

import json
import math
import struct
from typing import Iterator, Sequence

__all__ = ["CYCLES", "FAULT", "RUN", "STATUS", "LAST_STATUS", "CYCLES_HEADER", "clean_json", "cycles", "fault", "json_message",
           "kind_of", "read_cycles", "read_fault", "read_json"]

CYCLES, FAULT, RUN, STATUS, LAST_STATUS = b"C", b"F", b"R", b"S", b"E"
#: bytes before a ``C`` datagram's log times: the kind and the u32 count
CYCLES_HEADER = 5

_U32 = struct.Struct("<I")
_I64 = struct.Struct("<q")


# --- sender ---------------------------------------------------------------------------------------
def cycles(payloads: Sequence[bytes], log_times: Sequence[int], max_bytes: int) -> Iterator[tuple[bytes, int]]:
    """``C`` datagrams of at most ``max_bytes`` for messages of one size: (datagram, messages in it)."""
    size = len(payloads[0])
    per = max(1, (max_bytes - CYCLES_HEADER) // (size + 8))
    for i in range(0, len(payloads), per):
        p, t = payloads[i:i + per], log_times[i:i + per]
        k = len(p)
        yield CYCLES + struct.pack("<I%dq" % k, k, *t) + b"".join(p), k


def fault(ns: int, payload: bytes) -> bytes:
    return FAULT + _I64.pack(int(ns)) + bytes(payload)


def json_message(kind: bytes, msg: dict) -> bytes:
    return kind + json.dumps(clean_json(msg), separators=(",", ":")).encode()


def clean_json(obj):
    """NaN/inf -> None (JSON has neither)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    return obj


# --- receiver -------------------------------------------------------------------------------------
def kind_of(data: bytes) -> tuple[bytes, bytes]:
    """-> (kind byte, body)."""
    return data[:1], data[1:]


def read_cycles(body: bytes) -> tuple[tuple[int, ...], list[bytes]]:
    """A ``C`` body -> (log times ns, the messages)."""
    (n,) = _U32.unpack_from(body)
    times = struct.unpack_from("<%dq" % n, body, 4)
    payload = body[4 + 8 * n:]
    size = len(payload) // n if n else 0
    return times, [payload[i * size:(i + 1) * size] for i in range(n)]


def read_fault(body: bytes) -> tuple[int, bytes]:
    """An ``F`` body -> (log time ns, the message)."""
    (ns,) = _I64.unpack_from(body)
    return ns, body[8:]


def read_json(body: bytes):
    return json.loads(body)

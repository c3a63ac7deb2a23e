"""The client side of a serving daemon's control socket (``epneu-run --serve``): one JSON
request in, one JSON reply out. Used by ``epneu-ctl`` and by the live view's Foxglove
services (:mod:`epneu_rt.record.bridge`), so both speak to the daemon the same way and the
daemon's :meth:`~epneu_rt.serve.Server.handle` stays the one authority over its state.

A full accept queue (the kernel answers EAGAIN at once on a unix socket) is retried for
``BUSY_RETRY_S`` and then reported as :class:`Busy`, not as "no daemon"; the daemon's own
"busy" reply (its connections all taken) is retried the same way.
"""
from __future__ import annotations

import errno
import json
import socket
import time

__all__ = ["Busy", "NoDaemon", "request", "TIMEOUTS_S"]

#: how long a connect refused for a full queue (EAGAIN), or a "busy" reply, is retried (s)
BUSY_RETRY_S = 2.0
#: each request's reply deadline (s): a ``start`` arms (a prediction of seconds), a ``stop``
#: closes the log, a ``reset`` waits for fresh idle cycles; ``status`` answers at once, so a
#: stopped (SIGSTOP) or hung daemon is reported within seconds rather than after 600 s
TIMEOUTS_S = {"status": 5.0, "shutdown": 10.0, "reset": 60.0, "stop": 90.0, "start": 600.0}


class NoDaemon(Exception):
    """Nobody answered at the socket (absent, refused, not permitted, timed out, hung up)."""


class Busy(NoDaemon):
    """A daemon is there but takes no more connections now (its queue full); try again."""


def _once(path: str, data: bytes, timeout: float) -> bytes:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    s.settimeout(timeout)
    try:
        try:
            s.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise NoDaemon(f"no daemon at {path} ({exc.strerror or exc})") from None
        except PermissionError as exc:
            raise NoDaemon(f"cannot reach {path}: {exc.strerror} (is your user in the service's group?)") from None
        s.sendall(data)
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    except socket.timeout:
        raise NoDaemon(f"the daemon at {path} did not answer within {timeout:g} s "
                       "(stopped, or stuck?)") from None
    finally:
        s.close()
    return buf


def request(path: str, req: dict, timeout: float | None = None) -> dict:
    """Send one request, return the reply. ``timeout``: the reply's deadline (s; default the
    request's own, :data:`TIMEOUTS_S`). Raises :class:`Busy` when the daemon's queue stays
    full for :data:`BUSY_RETRY_S`, :class:`NoDaemon` when nobody answers."""
    if timeout is None:
        timeout = TIMEOUTS_S.get(req.get("request"), 10.0)
    data = json.dumps(req).encode() + b"\n"
    give_up = time.monotonic() + BUSY_RETRY_S
    pause = 0.005
    while True:
        try:
            buf = _once(path, data, timeout)
        except BlockingIOError as exc:   # EAGAIN: the accept queue is full
            busy = f"the daemon at {path} is busy (its connection queue is full: {exc.strerror})"
        except OSError as exc:
            if exc.errno != errno.EAGAIN:
                raise
            busy = f"the daemon at {path} is busy (its connection queue is full)"
        else:
            if not buf.strip():
                raise NoDaemon(f"the daemon at {path} closed the connection without a reply")
            reply = json.loads(buf.split(b"\n", 1)[0])
            if not (isinstance(reply, dict) and reply.get("busy")):
                return reply
            busy = f"the daemon at {path} is busy: {reply.get('reason')}"
        if time.monotonic() + pause > give_up:
            raise Busy(busy + f"; tried for {BUSY_RETRY_S:g} s")
        time.sleep(pause)
        pause = min(0.1, pause * 2)

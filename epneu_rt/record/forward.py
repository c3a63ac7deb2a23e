"""The sending end of the live view's datagrams: a serving daemon's experiment writer hands
what its live view would publish to the daemon's bridge process (:mod:`epneu_rt.record.bridge`,
the receiving end). The one wire format of both ends is :mod:`epneu_rt.record.datagrams`.

Its own module (split from :mod:`epneu_rt.record.live`, issue 28 item 4): a non-blocking unix
datagram sender with its own queue, unrelated to the Foxglove server there.
"""
from __future__ import annotations

import collections
import logging
import socket
from typing import Sequence

from . import datagrams

__all__ = ["Forward"]

# the live view's logger: its warnings read as the live view's, as before the split
log = logging.getLogger("epneu_rt.record.live")


class Forward:
    """A serving daemon's experiment writer hands its live view to the daemon's bridge process
    (:mod:`epneu_rt.record.bridge`, which serves for the daemon's whole life) as unix datagrams
    to ``path``. Never blocks: while the bridge's socket queue is full, datagrams wait here
    (at most :attr:`MAX_PENDING`, ~10 s of cycles, sent again in order at the next batch or
    tick), and beyond that the oldest are dropped and counted (``dropped`` messages; one
    warning line); a bridge that is gone switches forwarding off (one warning line). The file
    never depends on it.

    The datagrams' format: :mod:`epneu_rt.record.datagrams` (the bridge reads them with it)."""

    #: bytes per datagram at most (unix datagrams: the sender's buffer bounds them, 208 KiB)
    MAX_DATAGRAM = 32768
    #: datagrams held while the bridge is behind (a busy machine delays it by seconds: the
    #: kernel's queue holds ~1 s of cycles, net.unix.max_dgram_qlen = 10 datagrams)
    MAX_PENDING = 64

    def __init__(self, path: str):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_NONBLOCK | socket.SOCK_CLOEXEC)
        self.sent = 0
        self.dropped = 0
        self.off = False
        self.pending: collections.deque = collections.deque()   # (datagram, messages in it)
        self._warned = False

    @property
    def queued(self) -> int:
        """Messages waiting here for the bridge."""
        return sum(n for _, n in self.pending)

    def _send(self, data: bytes, n: int = 0) -> None:
        if self.off:
            self.dropped += n
            return
        self.pending.append((data, n))
        if len(self.pending) > self.MAX_PENDING:
            _, k = self.pending.popleft()
            self.dropped += k
            if not self._warned:
                self._warned = True
                log.warning("live view: the daemon's live-view process reads too slowly; batches are dropped "
                            "for the live view (the log file keeps every row)")
        self.flush()

    def flush(self) -> None:
        """Send what waits, in order, until the bridge's queue is full again."""
        while self.pending and not self.off:
            data, n = self.pending[0]
            try:
                self.sock.sendto(data, self.path)
            except BlockingIOError:
                return
            except OSError as exc:
                self.off = True
                self.dropped += self.queued
                self.pending.clear()
                log.warning("live view: the daemon's live-view process is gone (%s); forwarding off, the log "
                            "file is unaffected", exc.strerror or exc)
                return
            self.pending.popleft()
            self.sent += n

    def messages(self, kind: bytes, payloads: Sequence[bytes], log_times: Sequence[int]) -> None:
        n = len(payloads)
        if not n:
            return
        if kind == datagrams.FAULT:
            for data, ns in zip(payloads, log_times):
                self._send(datagrams.fault(ns, data), 1)
            return
        for data, k in datagrams.cycles(payloads, log_times, self.MAX_DATAGRAM):
            self._send(data, k)

    def json(self, kind: bytes, msg: dict) -> None:
        self._send(datagrams.json_message(kind, msg))

    def close(self) -> None:
        self.flush()
        self.dropped += self.queued       # still waiting at the end: never sent
        self.pending.clear()
        try:
            self.sock.close()
        except OSError:   # pragma: no cover
            pass

"""systemd's notify protocol (sd_notify(3)) in pure standard library.

The whole protocol is one datagram of ``KEY=VALUE`` lines sent to the
``AF_UNIX`` socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` names a Linux
abstract socket). ``WatchdogSec=`` in the unit sets ``$WATCHDOG_USEC`` (and
``$WATCHDOG_PID``); the service should then send ``WATCHDOG=1`` every half of
that time, or the manager kills it (``WatchdogSignal=``, default SIGABRT) and
applies ``Restart=``.

How epneu-rt uses it (the 1 kHz loop owns the watchdog — there is no pinger
thread, so a stuck loop really stops the pings):

* ``n = Notifier()`` at start-up (reads the environment; never raises);
* ``n.ready("armed ...")`` once arming has succeeded — not before;
* ``n.watchdog(now)`` from the loop thread once per *healthy* cycle, with the
  loop's own monotonic time in seconds; it sends at most one datagram per
  :attr:`Notifier.watchdog_interval` and otherwise returns after one compare;
* ``n.status(text)`` whenever a human-readable state changes (``systemctl status``);
* ``n.stopping()`` when shutdown begins.

Outside systemd (no ``$NOTIFY_SOCKET``) every call returns ``False`` and does
nothing. Send failures are counted in :attr:`Notifier.errors` and never raised:
the socket is non-blocking, so a manager that does not read cannot stall the loop.
"""
from __future__ import annotations

import math
import os
import socket
import time
from typing import Callable, Mapping

__all__ = ["Notifier"]

_WATCHDOG = b"WATCHDOG=1"
_READY = b"READY=1"
_STOPPING = b"STOPPING=1"


class Notifier:
    """A client of ``$NOTIFY_SOCKET``; see the module docstring for the life cycle.

    ``environ`` defaults to :data:`os.environ`; ``clock`` (default
    :func:`time.monotonic`) is read by :meth:`watchdog` only when it is called
    without ``now``. ``unset_environment=True`` removes the three variables from
    ``os.environ`` after reading them, so child processes do not inherit them.
    """

    def __init__(self, environ: Mapping[str, str] | None = None, *,
                 clock: Callable[[], float] = time.monotonic,
                 unset_environment: bool = False):
        env = os.environ if environ is None else environ
        self._clock = clock
        self._sock: socket.socket | None = None
        self._addr: str | bytes | None = None
        self._wd_timeout: float | None = None     # WATCHDOG_USEC in seconds
        self._wd_interval: float | None = None    # half of it: the ping period
        self._wd_next: float | None = None        # None = watchdog disabled
        self.socket_name: str | None = env.get("NOTIFY_SOCKET") or None
        self.sent = 0          # datagrams delivered
        self.watchdog_sent = 0  # of which WATCHDOG=1
        self.errors = 0        # failed sends (never raised)
        self.last_error: str | None = None
        self.problem: str | None = None  # why the environment was not usable, if it was not

        if self.socket_name is not None:
            self._addr = self._parse_address(self.socket_name)
            if self._addr is not None:
                try:
                    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                    s.setblocking(False)
                    self._sock = s
                except OSError as exc:
                    self.problem = f"cannot create notify socket: {exc}"
                    self._addr = None
        if self._sock is not None:
            self._setup_watchdog(env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID"))

        if unset_environment and environ is None:
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(name, None)

    # --- environment -------------------------------------------------------
    def _parse_address(self, name: str) -> str | bytes | None:
        if name.startswith("@"):
            if len(name) < 2:
                self.problem = "NOTIFY_SOCKET is '@' with no name"
                return None
            return b"\0" + os.fsencode(name[1:])
        if name.startswith("/"):
            return name
        # e.g. 'vsock:CID:PORT' (systemd >= 253 inside VMs) or a relative path
        self.problem = f"unsupported NOTIFY_SOCKET {name!r} (need an absolute path or @abstract)"
        return None

    def _setup_watchdog(self, usec: str | None, pid: str | None) -> None:
        if not usec:
            return
        if pid:
            try:
                if int(pid) != os.getpid():
                    self.problem = f"WATCHDOG_PID={pid} is not this process ({os.getpid()}); watchdog off"
                    return
            except ValueError:
                self.problem = f"WATCHDOG_PID={pid!r} is not a number; watchdog off"
                return
        try:
            us = int(usec)
        except ValueError:
            self.problem = f"WATCHDOG_USEC={usec!r} is not a number; watchdog off"
            return
        if us <= 0:
            return
        self._wd_timeout = us / 1e6
        self._wd_interval = self._wd_timeout / 2.0
        self._wd_next = -math.inf  # first healthy call pings at once

    # --- properties --------------------------------------------------------
    @property
    def enabled(self) -> bool:
        """True when a usable ``$NOTIFY_SOCKET`` was given (messages will be sent)."""
        return self._sock is not None

    @property
    def watchdog_enabled(self) -> bool:
        return self._wd_next is not None

    @property
    def watchdog_interval(self) -> float | None:
        """Seconds between ``WATCHDOG=1`` pings (half of ``WATCHDOG_USEC``), or None when off."""
        return self._wd_interval

    @property
    def watchdog_timeout(self) -> float | None:
        """``WATCHDOG_USEC`` in seconds (the manager's limit), or None when off."""
        return self._wd_timeout

    # --- messages ----------------------------------------------------------
    def watchdog(self, now: float | None = None) -> bool:
        """Ping the watchdog if one is due. The loop calls it after each cycle that was on time
        (never from another thread, never during a stall: a stalled loop must let the
        manager's watchdog expire).

        ``now``: monotonic time in seconds (the same clock on every call); read from the
        constructor's ``clock`` when omitted, as the loop does. Without a watchdog this is
        one comparison. Returns True only when a ping was sent.
        """
        nxt = self._wd_next
        if nxt is None:
            return False
        if now is None:
            now = self._clock()
        if now < nxt:
            return False
        # Schedule from now (not nxt + interval): after a stall there is no burst of catch-up pings.
        self._wd_next = now + self._wd_interval
        if self._send(_WATCHDOG):
            self.watchdog_sent += 1
            return True
        return False

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (plus ``STATUS=``): send once arming has succeeded."""
        if self._sock is None:
            return False
        msg = _READY if status is None else _READY + b"\n" + self._status_line(status)
        return self._send(msg)

    def status(self, text: str) -> bool:
        """``STATUS=text``: the line ``systemctl status`` shows."""
        if self._sock is None:
            return False
        return self._send(self._status_line(text))

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun."""
        if self._sock is None:
            return False
        msg = _STOPPING if status is None else _STOPPING + b"\n" + self._status_line(status)
        return self._send(msg)

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC=``: ask for more start-up/shutdown time (a long arming check)."""
        if self._sock is None:
            return False
        return self._send(b"EXTEND_TIMEOUT_USEC=%d" % max(0, int(seconds * 1e6)))

    def notify(self, *assignments: str) -> bool:
        """Send arbitrary ``KEY=VALUE`` assignments in one datagram."""
        if self._sock is None or not assignments:
            return False
        return self._send("\n".join(a.replace("\n", " ") for a in assignments).encode("utf-8", "replace"))

    def close(self) -> None:
        s, self._sock, self._wd_next = self._sock, None, None
        if s is not None:
            try:
                s.close()
            except OSError:
                pass

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- internals ---------------------------------------------------------
    @staticmethod
    def _status_line(text: str) -> bytes:
        return b"STATUS=" + str(text).replace("\n", " ").encode("utf-8", "replace")

    def _send(self, msg: bytes) -> bool:
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto(msg, self._addr)
        except Exception as exc:  # never into the loop: OSError (ENOENT, EAGAIN, ECONNREFUSED...), anything else
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True

    def __repr__(self) -> str:
        return (f"Notifier(socket={self.socket_name!r}, enabled={self.enabled}, "
                f"watchdog_interval={self._wd_interval}, sent={self.sent}, errors={self.errors})")

"""One bench, one daemon: advisory locks (flock) that refuse a second instance.

A lock is a small file holding the holder's PID, locked with ``flock(LOCK_EX | LOCK_NB)``
for the life of the process (the kernel releases it when the process ends, however it
ends: a killed daemon leaves no stale lock). Locked: each output file (beside it, as
``.NAME.lock``) and each CAN bench (``/run/lock/epneu-rt.can.<interface>.<channel>.lock``, or
the temporary directory where ``/run/lock`` is not writable).
"""
from __future__ import annotations

import fcntl
import os
import tempfile


class LockHeld(Exception):
    """Another process holds the lock. ``pid``: the holder (None if it could not be read)."""

    def __init__(self, what: str, path: str, pid: int | None):
        holder = f"PID {pid}" if pid else "another process"
        super().__init__(f"{what} is in use by {holder} (lock {path})")
        self.what, self.path, self.pid = what, path, pid


class InstanceLock:
    def __init__(self, path: str, what: str):
        self.path, self.what = path, what
        self._fd: int | None = None

    def acquire(self) -> "InstanceLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                pid = int(os.pread(fd, 32, 0).decode().strip() or 0) or None
            except (OSError, ValueError):
                pid = None
            os.close(fd)
            raise LockHeld(self.what, self.path, pid) from None
        os.ftruncate(fd, 0)
        try:
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:   # a full disk: the flock holds all the same, the holder goes unnamed
            pass
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)   # closing the descriptor releases the flock
            self._fd = None


def output_lock_path(path: str) -> str:
    d, name = os.path.split(os.path.abspath(path))
    return os.path.join(d, f".{name}.lock")


def bench_lock_path(interface: str, channel: str) -> str:
    base = "/run/lock" if os.access("/run/lock", os.W_OK) else tempfile.gettempdir()
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in f"{interface}.{channel}")
    return os.path.join(base, f"epneu-rt.can.{safe}.lock")

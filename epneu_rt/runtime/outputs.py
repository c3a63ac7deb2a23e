"""Files an entry point writes (a log, a summary, a calibration fragment): checked before anything
moves, and replaced only if they are regular files.

One check for every entry point (``epneu-run``'s ``record.path`` and ``--summary``,
``epneu-calibrate``'s ``--output`` and ``--summary``): a device node, a FIFO or a socket is
never opened nor replaced (``--output /dev/null`` as root would replace the system's
``/dev/null`` with a regular file; opening a FIFO blocks until a reader comes), a directory,
a folder that cannot be created or written and a (nearly) full file system are refused with
a :class:`~epneu_rt.errors.ConfigError` naming the option, before the bench is opened.
"""
from __future__ import annotations

import os
import stat
import tempfile

from ..errors import ConfigError

#: bytes that must be free for a summary or a fragment (a few kB) before the run starts
SUMMARY_MIN_FREE = 65536


def _not_regular(path: str) -> str | None:
    """What ``path`` is when it exists and is not a regular file (a symbolic link is
    followed: a link to ``/dev/null`` is a device); None for a regular or absent file."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None          # absent, or a dangling link (replaced, its target untouched)
    except OSError as exc:
        return f"not readable ({exc.strerror or exc})"
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a directory"
    kind = ("a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode) else
            "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a special file")
    return f"{kind}, not a regular file"


def check_output(key: str, path: str | None, need_free: int = SUMMARY_MIN_FREE) -> str:
    """The absolute path, if ``path`` can be written as a regular file with ``need_free``
    bytes free on its file system (its folder is created); else :class:`ConfigError` naming
    ``key``. Nothing is opened at ``path`` itself."""
    if not path or path.endswith(os.sep):
        raise ConfigError(key, f"must name a file, got {path!r}")
    path = os.path.abspath(path)
    what = _not_regular(path)
    if what == "a directory":
        raise ConfigError(key, f"{path} is a directory, not a file")
    if what is not None:
        raise ConfigError(key, f"{path} is {what}: refusing to write or replace it")
    folder = os.path.dirname(path)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ConfigError(key, f"cannot create the folder {folder}: {exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK | os.X_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise ConfigError(key, f"cannot write {path} (permission denied or read-only file system)")
    # a file system already (nearly) full: refused now rather than found after the run
    try:
        st = os.statvfs(folder)
        free = st.f_bavail * st.f_frsize
    except OSError:
        free = None
    if free is not None and free < need_free:
        raise ConfigError(key, f"no space for {path}: {free} bytes free on its file system, "
                               f"at least {need_free} needed")
    return path


def _umask() -> int:
    """The process's umask, read without changing it (os.umask sets it, a race with threads)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def write_replacing(key: str, path: str, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all: a new temporary file beside it (created
    exclusively: never a FIFO or a link someone left there), flushed to disk, renamed over
    ``path``. ``path`` is checked again just before the rename (it may have become a device
    or a FIFO since :func:`check_output`): :class:`ConfigError` naming ``key``, nothing
    replaced. An ``OSError`` of the write (a full disk) removes the temporary file and
    propagates."""
    folder, name = os.path.split(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    try:
        os.fchmod(fd, 0o666 & ~_umask())    # as open() would create it (mkstemp makes it 0600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        what = _not_regular(path)
        if what is not None:
            raise ConfigError(key, f"{path} is {what}: refusing to replace it")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise

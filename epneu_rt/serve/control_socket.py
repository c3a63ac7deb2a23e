"""The daemon's control socket (``serve.socket``): a unix stream socket, one JSON request per
connection (a line), one JSON reply (a line), served by one event-loop thread and two small
pools of threads (:class:`ControlSocket`). It knows nothing of the daemon but ``handle(request:
dict) -> dict`` (:meth:`epneu_rt.serve.server.Server.handle`)."""
from __future__ import annotations

import json
import logging
import os
import queue
import selectors
import socket
import stat
import threading
import time

from ..errors import ConfigError
from ..record import jsonable
from ..runtime.locks import InstanceLock

log = logging.getLogger("epneu_rt.serve")

MAX_REQUEST_BYTES = 65536


class _Conn:
    """One client connection of the control socket: its request bytes, then its reply."""

    __slots__ = ("sock", "fd", "inbuf", "out", "deadline", "since", "dispatched")

    def __init__(self, sock, now):
        self.sock, self.inbuf, self.out = sock, b"", None
        self.fd = sock.fileno()     # the key in ControlSocket._conns (a closed socket's fileno is -1)
        self.since = now
        self.deadline = now + ControlSocket.REQUEST_DEADLINE_S
        self.dispatched = False


class ControlSocket:
    """The control socket: a unix stream socket, one JSON request per connection (a line),
    one JSON reply (a line).

    One thread runs an event loop (``selectors``) over every connection: it accepts, reads
    each request against a deadline (``REQUEST_DEADLINE_S``; a client that sends nothing is
    closed), answers ``status`` itself at once, and hands the requests that wait (``start``
    arms for seconds, ``stop`` closes the log, ``reset`` waits for fresh idle cycles) to
    small fixed pools of threads: ``stop`` and ``shutdown`` have their own, so a flood of
    other requests never delays them. At most ``MAX_CONNECTIONS`` are open at once: beyond,
    the oldest that has not yet sent its request is closed; a pool whose queue is full
    answers ``busy`` (the client retries briefly). Replies are written by the event loop,
    against ``REPLY_DEADLINE_S``. Threads: 1 + ``WORKERS`` + ``STOP_WORKERS``, whatever comes."""

    MAX_CONNECTIONS = 256
    #: the event loop's share of one CPU (and of the GIL) at most: after a round of work it
    #: sleeps, GIL released, for (1 / DUTY - 1) times that round's CPU time
    DUTY = 0.25
    REQUEST_DEADLINE_S = 2.0
    REPLY_DEADLINE_S = 5.0
    WORKERS = 3
    STOP_WORKERS = 2
    QUEUE_LIMIT = 32             # waiting requests per pool; beyond: "busy"
    STOP_REQUESTS = ("stop", "shutdown")

    def __init__(self, path: str, handle):
        self.path = os.path.abspath(path)
        self.handle = handle
        self.lock = None
        self.sock = None
        self._ino = None             # the socket file we bound (dev, inode): only that one is ours to unlink
        self._thread = None
        self._closing = False
        self._conns = {}             # fd -> _Conn
        self._sel = None
        self._wake_r = self._wake_w = None
        self._replies = None         # (conn, reply) from the pools, written by the event loop
        self._pools = {}
        #: SCHED_FIFO priority for the socket's threads (0: SCHED_OTHER). A serving daemon whose
        #: loop runs SCHED_FIFO sets 1: a thread that holds the GIL must not be preempted by
        #: ordinary processes, or the loop waits for the GIL until that thread runs again
        self.priority = 0

    def open(self) -> "ControlSocket":
        folder = os.path.dirname(self.path)
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise ConfigError("serve.socket", f"cannot create the folder {folder}: {exc.strerror or exc}") from None
        # one daemon per socket: holding this lock makes a socket file there that nobody answers
        # on a stale one (its daemon is gone); one that answers is never taken over (another
        # program's, or a daemon whose lock file was deleted)
        self.lock = InstanceLock(os.path.join(folder, f".{os.path.basename(self.path)}.lock"),
                                 f"the control socket {self.path}").acquire()
        try:
            self._remove_stale()
        except ConfigError:
            self.lock.release()
            raise
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)      # created 0660: no window with wider permissions
        try:
            s.bind(self.path)
        except OSError as exc:
            s.close()
            self.lock.release()
            raise ConfigError("serve.socket", f"cannot bind {self.path}: {exc.strerror or exc}") from None
        finally:
            os.umask(old)
        os.chmod(self.path, 0o660)
        st = os.lstat(self.path)
        self._ino = (st.st_dev, st.st_ino)
        s.listen(socket.SOMAXCONN)   # the kernel's cap (4096): a burst of clients queues, not EAGAIN
        s.setblocking(False)
        self.sock = s
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._replies = queue.SimpleQueue()
        self._sel.register(s, selectors.EVENT_READ, "accept")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        for lane, n in (("stop", self.STOP_WORKERS), ("other", self.WORKERS)):
            self._pools[lane] = _Pool(f"control-{lane}", n, self.QUEUE_LIMIT, self._work, self._apply_priority)
        self._thread = threading.Thread(target=self._run, name="control-socket", daemon=True)
        self._thread.start()
        return self

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ConfigError("serve.socket", f"{self.path} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        probe.settimeout(1.0)
        try:
            probe.connect(self.path)
        except ConnectionRefusedError:
            pass                   # nobody listens: stale
        except OSError as exc:     # a full queue (EAGAIN), a timeout, no permission: someone may be there
            raise ConfigError("serve.socket", f"{self.path} may be in use (probing it: {exc.strerror or exc}); "
                                              "not taking it over") from None
        else:
            raise ConfigError("serve.socket", f"{self.path} is in use: a program answers on it (another "
                                              "daemon whose lock file was removed?); not taking it over")
        finally:
            probe.close()
        os.unlink(self.path)
        log.info("removed a stale control socket %s", self.path)

    # --- the event loop (its own thread) ---------------------------------------------
    def _apply_priority(self, current):
        """In the calling thread: take ``self.priority`` if it changed (returns the one taken)."""
        want = self.priority
        if want != current:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO if want > 0 else os.SCHED_OTHER, os.sched_param(want))
            except (OSError, AttributeError):
                pass
        return want

    def _run(self):
        sel = self._sel
        prio = 0
        while not self._closing:
            prio = self._apply_priority(prio)
            cpu0 = time.thread_time()
            self._round(sel)
            busy = time.thread_time() - cpu0
            if busy > 0.0005:       # a round of real work: keep to DUTY of a CPU
                time.sleep(min(0.05, busy * (1.0 / self.DUTY - 1.0)))

    def _round(self, sel):
        """One select and what came: accept, read, dispatch, write, drop the late."""
        now = time.monotonic()
        timeout = 0.25
        for c in self._conns.values():
            timeout = min(timeout, max(0.0, c.deadline - now))
        try:
            events = sel.select(timeout)
        except OSError:
            if self._closing:
                return
            time.sleep(0.01)
            return
        for key, mask in events:
            what = key.data
            if what == "accept":
                self._accept()
            elif what == "wake":
                self._drain_replies()
            elif mask & selectors.EVENT_READ:
                self._read(what)
            elif mask & selectors.EVENT_WRITE:
                self._write(what)
        now = time.monotonic()
        for c in [c for c in self._conns.values() if c.deadline < now]:
            self._drop(c)      # sent nothing in time, or does not read its reply

    def _accept(self):
        for _ in range(64):          # a burst at a time: the other clients get their turn
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:          # EMFILE and the like: drop the oldest idle one and go on
                self._evict()
                return
            conn.setblocking(False)
            if len(self._conns) >= self.MAX_CONNECTIONS:
                self._evict()
            c = _Conn(conn, time.monotonic())
            self._conns[c.fd] = c
            self._sel.register(conn, selectors.EVENT_READ, c)

    def _evict(self):
        """Room for a new client: close the oldest that has not sent its request yet."""
        waiting = [c for c in self._conns.values() if not c.dispatched]
        if waiting:
            self._drop(min(waiting, key=lambda c: c.since))

    def _drop(self, c):
        if self._conns.get(c.fd) is c:
            del self._conns[c.fd]
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError, OSError):
            pass
        c.sock.close()

    def _read(self, c):
        try:
            chunk = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        c.inbuf += chunk
        if chunk and b"\n" not in c.inbuf and len(c.inbuf) <= MAX_REQUEST_BYTES:
            return
        self._sel.unregister(c.sock)   # no more reading: the reply is written when it comes
        c.dispatched = True
        c.deadline = time.monotonic() + 600.0   # the pools' own work sets the reply's deadline
        if len(c.inbuf) > MAX_REQUEST_BYTES:
            return self._reply(c, {"ok": False, "reason": f"request larger than {MAX_REQUEST_BYTES} bytes"})
        try:
            request = json.loads(c.inbuf.split(b"\n", 1)[0].decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            return self._reply(c, {"ok": False, "reason": f"not a JSON request: {exc}"})
        except RecursionError:
            return self._reply(c, {"ok": False, "reason": "not a JSON request: nested too deeply"})
        kind = request.get("request") if isinstance(request, dict) else None
        if kind not in ("start", "stop", "reset", "shutdown"):
            return self._reply(c, self.handle(request))   # status (and the refusals): at once
        pool = self._pools["stop" if kind in self.STOP_REQUESTS else "other"]
        if not pool.put((c, request)):
            self._reply(c, {"ok": False, "busy": True, "state": None,
                            "reason": f"{pool.waiting()} requests waiting; try again"})

    def _work(self, item):
        """A pool's thread: the request's work, then the reply to the event loop."""
        c, request = item
        try:
            reply = self.handle(request)
        except BaseException as exc:   # handle answers for itself; this is the last resort
            reply = {"ok": False, "reason": f"internal error: {type(exc).__name__}"}
        self._replies.put((c, reply))
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass                     # the wake-up pipe is full: the loop is awake anyway

    def _drain_replies(self):
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError, OSError):
            pass
        while True:
            try:
                c, reply = self._replies.get_nowait()
            except Exception:
                return
            if self._conns.get(c.fd) is c:    # still open (not dropped at its deadline)
                self._reply(c, reply)

    def _reply(self, c, reply):
        try:
            c.out = json.dumps(jsonable(reply)).encode() + b"\n"
        except (RecursionError, OverflowError, ValueError, TypeError) as exc:
            c.out = json.dumps({"ok": False, "reason": f"internal error: {type(exc).__name__}"}).encode() + b"\n"
        c.deadline = time.monotonic() + self.REPLY_DEADLINE_S
        try:
            self._sel.register(c.sock, selectors.EVENT_WRITE, c)
        except (KeyError, ValueError):
            self._sel.modify(c.sock, selectors.EVENT_WRITE, c)
        self._write(c)

    def _write(self, c):
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)            # the client went away
            return
        c.out = c.out[n:]
        if not c.out:
            self._drop(c)

    def threads(self) -> int:
        """The threads the socket uses (the event loop and its pools): fixed."""
        return 1 + sum(p.size for p in self._pools.values())

    def close(self):
        self._closing = True
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(2.0)
        for p in self._pools.values():
            p.close()
        for c in list(self._conns.values()):
            self._drop(c)
        if self.sock is not None:
            try:
                self.sock.close()
            finally:
                self.sock = None
                self._unlink_ours()
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._sel is not None:
            self._sel.close()
        if self.lock is not None:
            self.lock.release()

    def _unlink_ours(self):
        """Remove the socket file only if it is still the one this daemon bound."""
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._ino:
                os.unlink(self.path)
        except OSError:
            pass


class _Pool:
    """A fixed number of threads taking work from one bounded queue (``put`` says False when
    it is full)."""

    def __init__(self, name, size, limit, work, priority=None):
        self.size, self.limit, self.work, self.priority = size, limit, work, priority
        self.q = queue.Queue()
        self._busy = 0
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(size)]
        for th in self.threads:
            th.start()

    def waiting(self) -> int:
        return self.q.qsize()

    def put(self, item) -> bool:
        if self.q.qsize() >= self.limit:
            return False
        self.q.put(item)
        return True

    def _run(self):
        prio = 0
        while True:
            item = self.q.get()
            if item is None:
                return
            if self.priority is not None:
                prio = self.priority(prio)
            self.work(item)

    def close(self):
        for _ in self.threads:
            self.q.put(None)

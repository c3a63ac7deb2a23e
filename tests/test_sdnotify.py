"""Notifier against a real AF_UNIX datagram socket standing in for systemd's $NOTIFY_SOCKET."""
from __future__ import annotations

import os
import socket
import threading
import time
import uuid

import pytest

from epneu_rt.runtime.sdnotify import Notifier


class Manager:
    """The service manager's end: a bound SOCK_DGRAM socket that records (arrival time, message)."""

    def __init__(self, address):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.01)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self):
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.drain_once()

    def drain_once(self):
        try:
            data = self.sock.recv(4096)
        except (socket.timeout, BlockingIOError):
            return
        self.messages.append((time.monotonic(), data.decode()))

    def drain(self):
        while True:
            n = len(self.messages)
            self.drain_once()
            if len(self.messages) == n:
                return

    def stop(self):
        self._stop.set()
        if self._thread:
            self._thread.join(2)
        self.sock.close()

    def times(self, text):
        return [t for t, m in self.messages if text in m.split("\n")]

    def texts(self):
        return [m for _, m in self.messages]


@pytest.fixture
def path_socket(tmp_path):
    path = str(tmp_path / "notify")
    m = Manager(path)
    yield path, m
    m.stop()


def env(sock, usec=None, pid=None):
    e = {"NOTIFY_SOCKET": sock}
    if usec is not None:
        e["WATCHDOG_USEC"] = str(usec)
    if pid is not None:
        e["WATCHDOG_PID"] = str(pid)
    return e


def test_ready_status_stopping_reach_the_socket(path_socket):
    path, m = path_socket
    n = Notifier(env(path))
    assert n.enabled and not n.watchdog_enabled and n.watchdog_interval is None
    assert n.ready("armed: ismc, 1000 Hz")
    assert n.status("running\nsecond line")
    assert n.stopping()
    m.drain()
    assert m.texts() == ["READY=1\nSTATUS=armed: ismc, 1000 Hz", "STATUS=running second line", "STOPPING=1"]
    assert n.sent == 3 and n.errors == 0


def test_interval_is_half_of_watchdog_usec_and_pid_is_checked(path_socket):
    path, _ = path_socket
    n = Notifier(env(path, usec=2_000_000, pid=os.getpid()))
    assert n.watchdog_enabled and n.watchdog_timeout == 2.0 and n.watchdog_interval == 1.0
    # WATCHDOG_PID names another process (e.g. a wrapper's): the pings are not ours to send
    other = Notifier(env(path, usec=2_000_000, pid=os.getpid() + 1))
    assert other.enabled and not other.watchdog_enabled and "WATCHDOG_PID" in other.problem
    assert other.watchdog(10.0) is False
    assert not Notifier(env(path, usec="junk")).watchdog_enabled
    assert not Notifier(env(path, usec=0)).watchdog_enabled


def test_watchdog_rate_limit_on_simulated_1khz_clock(path_socket):
    """Deterministic: 3 s of 1 ms cycles with WATCHDOG_USEC=200 ms -> one ping per ~100 ms, none in the stall."""
    path, m = path_socket
    m.start()
    n = Notifier(env(path, usec=200_000))
    sent_at = []
    for k in range(3000):
        now = k * 1e-3
        stalled = 1.0 <= now < 1.5  # the loop is stuck: it makes no call at all
        if not stalled and n.watchdog(now):
            sent_at.append(now)
        if k % 50 == 0:
            time.sleep(0.0005)  # let the manager thread keep its queue short
    time.sleep(0.05)
    assert n.errors == 0, n.last_error
    assert len(m.times("WATCHDOG=1")) == len(sent_at) == n.watchdog_sent
    before = [t for t in sent_at if t < 1.0]
    after = [t for t in sent_at if t >= 1.5]
    assert before[0] == 0.0 and len(before) == 10
    assert not [t for t in sent_at if 1.0 <= t < 1.5]
    # first healthy cycle after the stall pings at once (it is overdue), then every ~100 ms, no burst
    assert after[0] == pytest.approx(1.5) and len(after) == 15
    for seq in (before, after):
        gaps = [b - a for a, b in zip(seq, seq[1:])]
        assert all(0.1 - 1e-9 <= g <= 0.101 + 1e-9 for g in gaps), gaps


def test_watchdog_pings_follow_a_real_loop_and_stop_when_it_stalls(path_socket):
    """A 1 kHz loop thread calls watchdog() each healthy cycle, then stalls 0.6 s, then recovers."""
    path, m = path_socket
    m.start()
    n = Notifier(env(path, usec=100_000))  # ping every 50 ms
    assert n.watchdog_interval == pytest.approx(0.05)
    marks = {}
    sent: list[float] = []  # loop-side times of the cycles that pinged

    def loop():
        t0 = time.monotonic()
        nxt = t0
        phase_end = {"healthy": t0 + 0.5, "stalled": t0 + 1.1, "recovered": t0 + 1.6}
        marks["t0"] = t0
        for phase in ("healthy", "stalled", "recovered"):
            marks[phase] = time.monotonic()
            while True:
                now = time.monotonic()
                if now >= phase_end[phase]:
                    break
                if phase != "stalled" and n.watchdog(now):  # healthy cycle
                    sent.append(now)
                nxt += 1e-3
                time.sleep(max(0.0, nxt - time.monotonic()))
        marks["end"] = time.monotonic()

    threads_before = threading.active_count()
    t = threading.Thread(target=loop)
    t.start()
    t.join(5)
    time.sleep(0.05)
    assert threading.active_count() == threads_before  # the Notifier started no pinger thread
    pings = m.times("WATCHDOG=1")
    healthy = [t for t in sent if t < marks["stalled"]]
    recovered = [t for t in sent if t >= marks["recovered"]]
    # arrivals: allow one interval for a datagram in flight when the stall began
    stalled = [p for p in pings if marks["stalled"] + 0.05 <= p < marks["recovered"]]
    # ~0.5 s / 50 ms = 10 pings (+1 at start); allow scheduling noise but never more than the rate allows
    assert 7 <= len(healthy) <= 11, healthy
    assert len(pings) == len(sent) == n.watchdog_sent  # every ping the loop sent arrived
    gaps = [b - a for a, b in zip(sent, sent[1:])]
    assert min(gaps) >= 0.05, gaps  # rate-limited: never faster than half of WATCHDOG_USEC
    assert not [t for t in sent if marks["stalled"] <= t < marks["recovered"]]
    assert stalled == [], "pings must stop while the loop is stalled"
    assert 1 <= len(recovered) <= 11
    assert recovered[0] - marks["recovered"] < 0.01  # the first healthy cycle after the stall pings at once
    assert n.errors == 0


def test_abstract_socket(tmp_path):
    name = f"epneu-test-{uuid.uuid4().hex}"
    m = Manager("\0" + name)
    try:
        n = Notifier(env("@" + name, usec=1_000_000))
        assert n.enabled
        assert n.ready()
        assert n.watchdog(0.0) and not n.watchdog(0.2) and n.watchdog(0.5)
        m.drain()
        assert m.texts() == ["READY=1", "WATCHDOG=1", "WATCHDOG=1"]
    finally:
        m.stop()


def test_no_socket_does_nothing(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    for n in (Notifier(), Notifier({}), Notifier({"NOTIFY_SOCKET": ""})):
        assert not n.enabled and not n.watchdog_enabled and n.watchdog_interval is None
        assert n.ready() is False and n.status("x") is False and n.stopping() is False
        assert n.watchdog() is False and n.watchdog(123.0) is False
        assert n.sent == 0 and n.errors == 0


def test_unsupported_address_is_reported_not_raised():
    n = Notifier({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled and "unsupported" in n.problem and n.ready() is False


def test_send_errors_are_counted_never_raised(tmp_path):
    n = Notifier(env(str(tmp_path / "gone"), usec=100_000))  # nobody bound there
    assert n.enabled
    assert n.ready() is False
    assert n.watchdog(0.0) is False
    assert n.errors == 2 and "FileNotFoundError" in n.last_error


def test_manager_not_reading_never_blocks_the_loop(tmp_path):
    """A full receive queue must give EAGAIN (counted), not a blocked 1 kHz thread."""
    path = str(tmp_path / "notify")
    m = Manager(path)  # never drained
    try:
        n = Notifier(env(path, usec=2))  # interval 1 us: every call is due
        done = threading.Event()

        def hammer():
            for k in range(5000):
                n.watchdog(k * 1.0)
            done.set()

        threading.Thread(target=hammer, daemon=True).start()
        assert done.wait(5), "watchdog() blocked on a full socket"
        assert n.errors > 0 and n.watchdog_sent > 0
        assert "BlockingIOError" in n.last_error
    finally:
        m.stop()


def test_unset_environment(monkeypatch, path_socket):
    path, _ = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    n = Notifier(unset_environment=True)
    assert n.enabled and n.watchdog_enabled
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
    assert n.ready()


def test_watchdog_not_due_is_cheap(path_socket):
    path, _ = path_socket
    n = Notifier(env(path, usec=10_000_000))
    n.watchdog(0.0)
    t0 = time.perf_counter()
    for k in range(100_000):
        n.watchdog(1.0)
    per_call = (time.perf_counter() - t0) / 100_000
    assert n.watchdog_sent == 1
    assert per_call < 5e-6, per_call  # typically ~0.1 us

"""A serving daemon's live view (issue 16 item 4): the daemon's state on /epneu/status, each
experiment's cycles on /epneu/cycle, and the control requests as Foxglove services, through a
real WebSocket client (the `websockets` package speaking the Foxglove protocol) against the
real `epneu-run --serve` on the sim backend in real time. Nothing here depends on the
machine's speed: the tests wait for states, and compare what arrived with the file's rows."""
from __future__ import annotations

import json
import os
import signal
import socket
import struct
import threading
import time

import pytest
from mcap.reader import make_reader

from epneu_rt.record.bridge import services_allowed
from epneu_rt.record.fields import CYCLE_TOPIC
from epneu_rt.record.live import Forward, STATUS_TOPIC
from test_serve import TIMEOUT, Daemon

import websockets.sync.client as websockets_sync  # noqa: E402  (a test dependency: never skipped)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")

SERVICES = {"/epneu/status", "/epneu/start", "/epneu/stop", "/epneu/reset", "/epneu/shutdown"}


class FoxgloveClient:
    """serverInfo, advertise (subscribes to every channel), advertiseServices, messageData,
    serviceCallResponse / serviceCallFailure."""

    def __init__(self, url):
        self.ws = websockets_sync.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                          open_timeout=30, max_size=None)
        self.server_info = None
        self.services = {}
        self.subs = {}
        self.times = {}
        self.status = []
        self.replies = {}
        self.cond = threading.Condition()
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            for m in self.ws:
                with self.cond:
                    self._message(m)
                    self.cond.notify_all()
        except Exception as exc:      # the server closes at the daemon's end
            self.error = exc

    def _message(self, m):
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "serverInfo":
                self.server_info = j
            elif j["op"] == "advertise":
                subs = []
                for ch in j["channels"]:
                    sid = len(self.subs) + 1
                    self.subs[sid] = ch["topic"]
                    subs.append({"id": sid, "channelId": ch["id"]})
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif j["op"] == "advertiseServices":
                for s in j["services"]:
                    self.services[s["name"]] = s
            elif j["op"] == "serviceCallFailure":
                self.replies[j["callId"]] = ("failure", j["message"])
        elif m[0] == 0x01:            # messageData: u8 op, u32 subscription, u64 log time, payload
            sub, ns = struct.unpack_from("<IQ", m, 1)
            topic = self.subs[sub]
            self.times.setdefault(topic, []).append(ns)
            if topic == STATUS_TOPIC:
                self.status.append(json.loads(bytes(m[13:])))
        elif m[0] == 0x03:            # serviceCallResponse: u8, u32 service, u32 call, u32 len, encoding, payload
            _, call, n = struct.unpack_from("<III", m, 1)
            self.replies[call] = ("reply", json.loads(bytes(m[13 + n:])))

    def wait(self, pred, what, timeout=TIMEOUT):
        end = time.monotonic() + timeout
        with self.cond:
            while not pred():
                left = end - time.monotonic()
                assert left > 0 and self.thread.is_alive(), f"timed out waiting for {what} ({self.error})"
                self.cond.wait(min(left, 0.5))

    def call(self, name, body, call_id):
        self.wait(lambda: name in self.services, f"the service {name}")
        payload = json.dumps(body).encode()
        self.ws.send(struct.pack("<BIII", 0x02, self.services[name]["id"], call_id, 4) + b"json" + payload)
        self.wait(lambda: call_id in self.replies, f"the reply to {name}")
        return self.replies[call_id]

    def state(self):
        return self.status[-1]["state"] if self.status else None

    def close(self):
        try:
            self.ws.close()
        except Exception:
            pass
        self.thread.join(timeout=10)


def _live(d):
    live = d.until(lambda st: st["state"] == "idle", "idle")["live"]
    assert live is not None, "the live view did not start"
    return live


def _file_cycle_count(path):
    with open(path, "rb") as fh:
        return sum(1 for _ in make_reader(fh).iter_messages(topics=[CYCLE_TOPIC]))


@pytest.mark.slow
def test_state_cycles_and_the_requests_as_foxglove_services(tmp_path):
    d = Daemon(tmp_path, {"live": {"port": 0, "services": "auto"}}).start().wait_up()
    c = None
    try:
        live = _live(d)
        assert live["services"] is True           # bound to 127.0.0.1: auto offers them
        line = d.ctl("status").stdout
        assert f"live view {live['url']} (services)" in line, line
        c = FoxgloveClient(live["url"])
        c.wait(lambda: set(c.services) == SERVICES, "the five services")
        assert "services" in c.server_info["capabilities"]
        c.wait(lambda: c.state() == "idle", "the idle state on /epneu/status")
        assert c.status[-1]["serve"]["state"] == "idle"

        # a refusal is a reply, not a service error, and changes nothing
        kind, r = c.call("/epneu/start", {"set": ["no.such_key=1"]}, 1)
        assert kind == "reply" and r["ok"] is False and r["reason"] == "config error: no: unknown key", r
        kind, r = c.call("/epneu/stop", {}, 2)
        assert kind == "reply" and r["ok"] is False, r
        # not a JSON object: the service fails, the daemon is not asked
        kind, msg = c.call("/epneu/start", [1, 2], 3)
        assert kind == "failure" and "JSON object" in msg

        kind, r = c.call("/epneu/start", {"duration": 1.5, "set": ["controller.tf=1.0"]}, 4)
        assert kind == "reply" and r["ok"] is True and r["design"]["tf"] == 1.0, r
        exp = r["experiment"]
        c.wait(lambda: any(s["state"] == "running" and s.get("experiment") == exp for s in c.status), "running")
        st = d.until(lambda s: s["state"] == "idle" and (s["last"] or {}).get("experiment") == exp, "the end")
        mcap = st["last"]["mcap"]
        n_file = _file_cycle_count(mcap)
        c.wait(lambda: c.state() == "idle" and len(c.times.get(CYCLE_TOPIC, [])) >= 0.9 * n_file,
               "the experiment's cycles")
        got = list(c.times[CYCLE_TOPIC])
        assert 0.9 * n_file <= len(got) <= n_file, (len(got), n_file)
        assert all(b > a for a, b in zip(got, got[1:])), "log times must increase"

        # a second experiment: its cycles keep increasing log times after the first one's
        kind, r = c.call("/epneu/start", {"duration": 0.5}, 5)
        assert r["ok"] is True, r
        d.until(lambda s: s["state"] == "idle" and (s["last"] or {}).get("experiment") == r["experiment"], "the end")
        c.wait(lambda: len(c.times[CYCLE_TOPIC]) > len(got), "the second experiment's cycles")
        both = c.times[CYCLE_TOPIC]
        assert both[len(got)] > got[-1]

        kind, r = c.call("/epneu/status", {}, 6)
        assert r["ok"] is True and r["state"] == "idle" and r["live"]["url"] == live["url"]
        kind, r = c.call("/epneu/shutdown", {}, 7)
        assert r["ok"] is True and r.get("shutdown") is True
        assert d.proc.wait(TIMEOUT) == 0
    finally:
        if c is not None:
            c.close()
        d.stop()
    assert "live view stopped" in d.err


@pytest.mark.slow
def test_services_need_an_explicit_choice_off_loopback(tmp_path):
    assert not services_allowed(False, "127.0.0.1")   # live.services' default: none, on loopback too
    assert services_allowed("auto", "127.0.0.1") and services_allowed("auto", "::1")
    assert services_allowed("auto", "localhost")
    assert not services_allowed("auto", "0.0.0.0") and not services_allowed("auto", "192.168.1.5")
    assert services_allowed(True, "0.0.0.0") and not services_allowed(False, "127.0.0.1")
    d = Daemon(tmp_path, {"live": {"port": 0, "bind": "0.0.0.0", "services": "auto"}}).start().wait_up()
    c = None
    try:
        live = _live(d)
        assert live["services"] is False
        c = FoxgloveClient(live["url"].replace("0.0.0.0", "127.0.0.1"))
        c.wait(lambda: c.state() == "idle", "the idle state on /epneu/status")   # state: still shown
        assert "services" not in (c.server_info.get("capabilities") or [])
        assert c.services == {}
    finally:
        if c is not None:
            c.close()
        d.stop()


@pytest.mark.slow
def test_the_daemon_outlives_its_live_view(tmp_path):
    d = Daemon(tmp_path).start().wait_up()
    try:
        _live(d)
        pids = [int(p) for p in os.popen(f"pgrep -P {d.proc.pid} -f epneu_rt.record.bridge").read().split()]
        assert len(pids) == 1, pids
        os.kill(pids[0], signal.SIGKILL)
        d.until(lambda s: s["live"] is None, "the live view reported gone")
        r = d.ctl("start", "--duration", "0.5")
        assert r.returncode == 0, r.stderr
        st = d.until(lambda s: s["state"] == "idle" and s["last"] is not None, "the end")
        assert st["last"]["record"]["dropped"] == 0 and st["last"]["faults"] == 0
        assert _file_cycle_count(st["last"]["mcap"]) == st["last"]["record"]["messages"]
    finally:
        assert d.stop() == 0
    assert "live view: its process ended" in d.err


def test_forwarding_never_blocks_and_counts_what_it_drops(tmp_path):
    payloads, times = [bytes(172)] * 5000, list(range(5000))
    gone = Forward(str(tmp_path / "nobody"))
    gone.messages(b"C", payloads, times)             # no bridge: off, every message counted
    assert gone.off and gone.dropped == 5000 and gone.sent == 0
    path = str(tmp_path / "slow")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)                                    # a bridge that never reads
    try:
        f = Forward(path)
        for _ in range(20):                          # a blocking send would hang here
            f.messages(b"C", payloads, times)
        assert f.dropped > 0 and f.sent + f.dropped + f.queued == 20 * 5000 and not f.off
        assert len(f.pending) == Forward.MAX_PENDING  # bounded: the oldest were dropped
        rx.setblocking(False)
        first = rx.recv(1 << 20)
        n = struct.unpack_from("<I", first, 1)[0]
        assert first[:1] == b"C" and len(first) == 5 + n * (8 + 172) <= Forward.MAX_DATAGRAM
        # the bridge catches up: what waited goes out, in order, at the next flush
        waiting, sent = f.queued, f.sent
        while f.pending:
            while True:
                try:
                    rx.recv(1 << 20)
                except BlockingIOError:
                    break
            f.flush()
        assert f.sent == sent + waiting and f.sent + f.dropped == 20 * 5000
    finally:
        rx.close()

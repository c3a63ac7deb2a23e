"""The live view (issue 14 item 1): a real Foxglove WebSocket client (the `websockets` package
speaking the protocol) against realtime runs of the real CLI; the status line on a terminal
(item 3). Nothing here depends on wall-clock speed: the cycles that arrive are compared with
the file's own cycles, not with a clock."""
import json
import os
import re
import select
import socket
import struct
import subprocess
import threading
import time

import pytest
from mcap.reader import make_reader

from conftest import BIN, ROOT
from epneu_rt import config
from epneu_rt.errors import ConfigError
from epneu_rt.record.fields import CYCLE_TOPIC, FAULT_TOPIC
from epneu_rt.record.live import RUN_TOPIC, STATUS_TOPIC

import websockets.sync.client as websockets_sync  # noqa: E402  (a test dependency: never skipped)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")

URL = re.compile(r"live view: (ws://\S+)")


def _start(tmp_path, *extra, duration="4"):
    out = tmp_path / "run.mcap"
    args = [os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", duration,
            "--output", str(out), "--set", "live.port=0", *extra]
    p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return p, out


def _wait_url(p, timeout=120.0):
    """Read the daemon's stderr until it names the live view's address; -> (url, lines so far)."""
    lines = []
    buf = b""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r, _, _ = select.select([p.stderr], [], [], 0.5)
        if not r:
            if p.poll() is not None:
                break
            continue
        chunk = os.read(p.stderr.fileno(), 65536)
        if not chunk:
            break
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            lines.append(line.decode(errors="replace"))
            m = URL.search(lines[-1])
            if m:
                return m.group(1), lines
    return None, lines


class Client:
    """A Foxglove WebSocket protocol client: serverInfo, advertise, subscribe, messageData."""

    def __init__(self, url, topics):
        self.ws = websockets_sync.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                          open_timeout=30, max_size=None)
        self.topics = topics
        self.server_info = None
        self.channels = {}          # topic -> advertised channel
        self.subs = {}              # subscription id -> topic
        self.times = {t: [] for t in topics}
        self.payloads = {t: [] for t in topics}
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        next_id = 1
        try:
            for m in self.ws:
                if isinstance(m, str):
                    j = json.loads(m)
                    if j["op"] == "serverInfo":
                        self.server_info = j
                    elif j["op"] == "advertise":
                        subs = []
                        for ch in j["channels"]:
                            self.channels[ch["topic"]] = ch
                            if ch["topic"] in self.topics:
                                self.subs[next_id] = ch["topic"]
                                subs.append({"id": next_id, "channelId": ch["id"]})
                                next_id += 1
                        if subs:
                            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif m[0] == 0x01:     # messageData: u8 op, u32 subscription, u64 log time, payload
                    sub, ns = struct.unpack_from("<IQ", m, 1)
                    topic = self.subs.get(sub)
                    if topic is not None:
                        self.times[topic].append(ns)
                        if topic != CYCLE_TOPIC:
                            self.payloads[topic].append(bytes(m[13:]))
        except Exception as exc:      # the server closes at the end of the run
            self.error = exc

    def close(self):
        try:
            self.ws.close()
        except Exception:
            pass
        self.thread.join(timeout=10)


def _file_cycles(path):
    """(log times of the file's cycle messages, {topic: (schema name, schema encoding, encoding)})."""
    times, chans = [], {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            chans[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
        for _, channel, message in reader.iter_messages(topics=[CYCLE_TOPIC]):
            times.append(message.log_time)
    return times, chans


@pytest.mark.slow
def test_a_foxglove_client_receives_the_cycles_of_a_realtime_run(tmp_path):
    p, out = _start(tmp_path)
    try:
        url, lines = _wait_url(p)
        assert url and url.startswith("ws://127.0.0.1:"), "\n".join(lines)
        c = Client(url, {CYCLE_TOPIC, STATUS_TOPIC, RUN_TOPIC, FAULT_TOPIC})
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    c.close()
    assert p.returncode == 0, err.decode()
    assert c.ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    assert c.server_info and c.server_info["op"] == "serverInfo"
    file_times, file_chans = _file_cycles(out)
    # the live channels are the file's: same schema, schema encoding and message encoding
    for topic in (CYCLE_TOPIC, FAULT_TOPIC):
        ch = c.channels[topic]
        assert (ch["schemaName"], ch["schemaEncoding"], ch["encoding"]) == file_chans[topic]
    got = c.times[CYCLE_TOPIC]
    assert got, "no cycle arrived"
    assert set(got) <= set(file_times)            # the file's cycles, with the file's log times
    assert got == sorted(got)
    since = [t for t in file_times if t >= got[0]]   # the cycles published once subscribed
    fraction = len(set(got)) / len(since)
    print(f"live view: {len(set(got))} of {len(since)} cycles after subscribing ({100 * fraction:.1f} %), "
          f"{len(got)} of {len(file_times)} in all")
    assert fraction >= 0.9
    # the run's configuration and design, and once-a-second status messages
    run = json.loads(c.payloads[RUN_TOPIC][0])
    assert run["config"]["loop"]["mode"] == "realtime" and run["design"]["tf"] == 2.0
    status = [json.loads(b) for b in c.payloads[STATUS_TOPIC]]
    assert len(status) >= 2
    assert status[-1]["state"] == "stopped" and status[-1]["cycles"] == len(file_times) - 1   # the stop row is no cycle
    running = [s for s in status if s["state"] == "running" and s["window_cycles"]]
    assert running and all(s["compute_us"]["p50"] <= s["compute_us"]["p99"] <= s["compute_us"]["max"]
                           for s in running)
    assert all(s["faults"] == [] for s in status)


@pytest.mark.slow
def test_a_busy_port_warns_and_the_run_records_every_row(tmp_path):
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        out = tmp_path / "run.mcap"
        r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "1.5",
                            "--output", str(out), "--set", f"live.port={port}", "--summary",
                            str(tmp_path / "s.json")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        blocker.close()
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if "live view off" in ln]
    assert len(warn) == 1 and f"127.0.0.1:{port}" in warn[0] and "in use" in warn[0], r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    times, _ = _file_cycles(out)
    # every cycle, and the final safe write after them (the stop row)
    assert len(times) == s["record"]["rows"] == s["record"]["written"] == s["timing"]["cycles"] + 1 > 1
    assert not s["record"].get("dropped")


def _read_advertise(s):
    """Raw socket: the HTTP upgrade answer, then text frames until the advertise -> channel ids."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += s.recv(4096)
    head, buf = buf.split(b"\r\n\r\n", 1)
    assert b" 101 " in head.split(b"\r\n", 1)[0], head
    while True:
        while len(buf) < 2:
            buf += s.recv(4096)
        n, off = buf[1] & 0x7F, 2
        if n == 126:
            while len(buf) < 4:
                buf += s.recv(4096)
            n, off = struct.unpack(">H", buf[2:4])[0], 4
        elif n == 127:
            while len(buf) < 10:
                buf += s.recv(4096)
            n, off = struct.unpack(">Q", buf[2:10])[0], 10
        while len(buf) < off + n:
            buf += s.recv(65536)
        frame, buf = buf[off:off + n], buf[off + n:]
        if frame[:1] == b"{":
            j = json.loads(frame)
            if j.get("op") == "advertise":
                return [ch["id"] for ch in j["channels"]]


@pytest.mark.slow
def test_a_client_that_never_reads_does_not_cost_the_file_a_row(tmp_path):
    """A client subscribes to everything, then stops reading: the server drops its oldest
    messages (one warning line), the run ends and the file has every row."""
    p, out = _start(tmp_path, "--set", "loop.rate_hz=5000", "--summary", str(tmp_path / "s.json"),
                    duration="6")
    try:
        url, lines = _wait_url(p)
        assert url, "\n".join(lines)
        host, port = url[len("ws://"):].rsplit(":", 1)
        # a raw socket: the handshake, one subscribe, then never another read
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # before connect: a small window
        s.settimeout(30)
        s.connect((host, int(port)))
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                  b"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")
        channels = _read_advertise(s)
        sub = json.dumps({"op": "subscribe", "subscriptions": [{"id": i + 1, "channelId": c}
                                                               for i, c in enumerate(channels)]})
        payload = sub.encode()
        mask = b"\x01\x02\x03\x04"
        frame = bytes([0x81, 0x80 | 126]) + struct.pack(">H", len(payload)) + mask + \
            bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        s.sendall(frame)
        _, err = p.communicate(timeout=300)
        s.close()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = err.decode()
    assert p.returncode == 0, err
    slow = [ln for ln in err.splitlines() if "reads too slowly" in ln]
    assert len(slow) <= 1, err
    assert not [ln for ln in err.splitlines() if "live view (foxglove-sdk)" in ln], err
    summary = json.loads((tmp_path / "s.json").read_text())
    times, _ = _file_cycles(out)
    assert len(times) == summary["record"]["rows"] == summary["record"]["written"] == summary["timing"]["cycles"] + 1 > 1
    assert not summary["record"].get("dropped")
    print(f"slow client: {'warned' if slow else 'no warning (the kernel buffers held it)'}; "
          f"{len(times)} rows in the file")


@pytest.mark.slow
def test_fast_mode_serves_nothing_unless_asked(tmp_path):
    # a listener on the port: if fast mode served there, it would warn that the port is busy
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        base = [os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--fast", "--duration", "1",
                "--output", str(tmp_path / "f.mcap"), "--set", f"live.port={port}"]
        off = subprocess.run(base, cwd=ROOT, capture_output=True, text=True, timeout=300)
        on = subprocess.run(base + ["--set", "live.enabled=true"], cwd=ROOT, capture_output=True, text=True,
                            timeout=300)
    finally:
        blocker.close()
    assert off.returncode == 0 and on.returncode == 0, off.stderr + on.stderr
    assert "live view" not in off.stderr
    assert "live view off" in on.stderr            # asked for: it tried, the port was taken


def test_fast_mode_when_asked_serves_a_free_port(tmp_path):
    r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--fast", "--duration",
                        "1", "--output", str(tmp_path / "f.mcap"), "--set", "live.enabled=true",
                        "--set", "live.port=0"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert URL.search(r.stderr), r.stderr


def test_live_configuration():
    c = config.load("configs/ideal.yaml")
    assert dict(c.live) == {"enabled": "auto", "bind": "127.0.0.1", "port": 8765, "services": False}
    for ok in ("live.enabled=true", "live.enabled=false", "live.enabled=auto", "live.bind=0.0.0.0",
               "live.services=true", "live.services=false", "live.services=auto",
               "live.bind=::1", "live.bind=bench-pc.lab", "live.port=0", "live.port=65535"):
        config.load("configs/ideal.yaml", [ok])
    bad = {"live.enabled='true'": "live.enabled", "live.enabled=1": "live.enabled",
           "live.enabled=on_realtime": "live.enabled", "live.port=65536": "live.port",
           "live.port=-1": "live.port", "live.port=8765.5": "live.port", "live.bind=''": "live.bind",
           "live.bind='not a host'": "live.bind", "live.bind=http://bench": "live.bind",
           "live.portt=1": "live.portt", "live.services=yes_please": "live.services"}
    for item, key in bad.items():
        with pytest.raises(ConfigError) as e:
            config.load("configs/ideal.yaml", [item])
        assert f"{key}:" in str(e.value), (item, str(e.value))
    with pytest.raises(ConfigError, match="live.enabled: true needs record.enabled"):
        config.load("configs/ideal.yaml", ["live.enabled=true", "record.enabled=false"])


def test_bad_live_configuration_exits_2_naming_the_key(epneu_run_here):
    r = epneu_run_here("--config", "configs/ideal.yaml", "--set", "live.port=70000", "--duration", "0.1")
    assert r.returncode == 2
    assert "live.port" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = epneu_run_here("--config", "configs/ideal.yaml", "--set", "live.services=sometimes", "--duration", "0.1")
    assert r.returncode == 2
    assert "live.services" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _layout(name):
    return json.loads(open(os.path.join(ROOT, "docs", "foxglove", name)).read())


@pytest.mark.parametrize("name", ["epneu.json", "epneu-serve.json"])
def test_the_layout_plots_the_papers_signals(name):
    layout = _layout(name)
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    paths = {p["value"] for cfg in panels.values() for p in cfg.get("paths", [])}
    # the message's field names (ROS 2 lower case: u_P is u_cmd_p, p_N is p_n in the message)
    for field in ("y", "y_ref", "u_cmd_p", "p_n", "f_ext_ref", "f_ext"):   # f_ext*: Fig. 2 (issue 27)
        assert f"{CYCLE_TOPIC}.{field}" in paths
    # sigma through the user script (below), by its message name
    assert any("(event.message as any).sigma" in s["sourceCode"] for s in layout["userNodes"].values())
    # |sigma| on a log scale: log10|sigma| from the layout's user script
    scripts = layout["userNodes"]
    assert any("Math.log10(Math.abs(" in s["sourceCode"] for s in scripts.values())
    assert any(p.startswith("/studio_script/") for p in paths)
    # u_N, which the message does not store, from the same script: -u_P, u_P in the safe state
    assert "/studio_script/epneu_sigma.u_cmd_n" in paths
    assert any("u_cmd_n: safe ? uP : -uP" in s["sourceCode"] and "(8 | 32)" in s["sourceCode"]
               for s in scripts.values())
    from epneu_rt.record.cdr import CycleEncoding
    msg_names = CycleEncoding().msg_names
    for p in paths:
        if p.startswith(CYCLE_TOPIC + "."):
            assert p.split(".", 1)[1] in msg_names, p


def test_the_serve_layout_is_the_layout_plus_the_services():
    """docs/foxglove/epneu-serve.json: the same plots and user script as epneu.json, and
    Call Service panels that name services the bridge offers, with a request it accepts."""
    from epneu_rt.record.bridge import _START_SCHEMA, SERVICE_REQUESTS
    base, serve = _layout("epneu.json"), _layout("epneu-serve.json")
    plots = {k: v for k, v in base["configById"].items() if k.startswith("Plot!")}
    assert {k: v for k, v in serve["configById"].items() if k.startswith("Plot!")} == plots
    assert serve["userNodes"] == base["userNodes"]
    assert serve["configById"]["RawMessages!status"]["topicPath"] == STATUS_TOPIC
    calls = {k: v for k, v in serve["configById"].items() if k.startswith("CallService!")}
    names = {cfg["serviceName"] for cfg in calls.values()}
    assert "/epneu/start" in names and names <= {f"/epneu/{k}" for k in SERVICE_REQUESTS}
    for cfg in calls.values():
        body = json.loads(cfg["requestPayload"])          # the panel sends it as typed
        assert isinstance(body, dict)
        if cfg["serviceName"] == "/epneu/start":
            assert set(body) <= set(_START_SCHEMA["properties"])


def test_status_and_status_line_from_rows():
    """The writer's status (without a server): counters from the flags, percentiles over one
    window (then a new one: memory stays bounded), faults named on the line."""
    import io

    from epneu_rt.record.fields import CYCLE_FIELDS, FIELD_INDEX, FLAG_FAULTED, FLAG_OVERRUN
    from epneu_rt.record.live import LiveView

    out = io.StringIO()
    lv = LiveView(CYCLE_FIELDS, status_line=True, out=out)
    assert lv.server is None
    rows = []
    for k in range(1000):
        r = [0.0] * len(CYCLE_FIELDS)
        r[FIELD_INDEX["t"]] = k * 1e-3
        r[FIELD_INDEX["sigma"]] = -2e-4
        r[FIELD_INDEX["u"]] = 0.5
        r[FIELD_INDEX["compute_us"]] = float(k)          # 0 .. 999
        r[FIELD_INDEX["wakeup_us"]] = float("nan") if k == 7 else 10.0
        r[FIELD_INDEX["flags"]] = float(FLAG_OVERRUN if k % 250 == 0 else 0)
        rows.append(tuple(r))
    lv.rows(rows)
    t0 = time.monotonic()
    lv.tick(now=t0 + 10)
    assert lv.watch.w_comp == [] and lv.watch.w_wake == []       # a new window began
    line = out.getvalue().strip().splitlines()[-1]
    assert line == "epneu-run: t = 1.0 s  |sigma| = 0.2 mm  u = +0.500 V  overruns 4  faults none", line
    s = lv.watch.status()
    assert s["window_cycles"] == 0 and s["cycles"] == 1000 and s["overruns"] == 4
    lv.rows(rows[:100])
    s = lv.watch.status()
    assert s["compute_us"] == {"p50": 49.0, "p99": 98.0, "max": 99.0} and s["wakeup_us"]["max"] == 10.0
    assert s["state"] == "running" and s["max_compute_us"] == 999.0
    lv.fault(json.dumps({"t": 1.0, "kind": "stroke_limit", "detail": {}}).encode())
    bad = list(rows[-1])
    bad[FIELD_INDEX["flags"]] = float(FLAG_FAULTED)
    lv.rows([tuple(bad)])
    lv.tick(now=t0 + 20)
    assert out.getvalue().strip().splitlines()[-1].endswith("faults 1 (stroke_limit)")
    assert lv.watch.status()["state"] == "faulted"
    assert lv.close() is True

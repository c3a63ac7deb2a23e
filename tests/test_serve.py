"""`epneu-run --serve` end to end: the real CLI in a subprocess on the sim backend in real
time, a real unix-socket client and the real `epneu-ctl`. No test depends on the machine's
speed: they wait for states and count cycles, with generous timeouts."""
from __future__ import annotations

import json
import os
import signal
import socket
import stat
import subprocess
import time

import pytest
import yaml

from conftest import BIN
from epneu_rt.record import read_cycles

TIMEOUT = 120.0

BASE = {
    "hal": {"backend": "sim"},
    # real time on a shared machine: count overruns (a late cycle cannot hurt the simulated plant)
    "loop": {"mode": "realtime", "duration": 1.0, "overrun_policy": "count", "priority": 0, "lock_memory": False},
    # a piston held at rest, no external force: a loaded machine's skipped cycles (real time)
    # cannot make an experiment diverge; the safety supervisor stays on
    "reference": {"kind": "constant", "value": 0.0},
    "disturbance": [],
    # the live view's process serves for the daemon's life: on any free port, so that daemons
    # of other tests (or a bench's own on 8765) never collide (tests/test_serve_live.py)
    "live": {"port": 0},
}


class Daemon:
    def __init__(self, tmp_path, extra=None, name="d"):
        self.dir = tmp_path
        self.sock = str(tmp_path / f"{name}.sock")
        cfg = json.loads(json.dumps(BASE))
        cfg["record"] = {"path": str(tmp_path / "runs" / "sim.mcap")}
        cfg["serve"] = {"socket": self.sock}
        for k, v in (extra or {}).items():
            cfg.setdefault(k, {}).update(v) if isinstance(v, dict) else cfg.__setitem__(k, v)
        self.config = tmp_path / f"{name}.yaml"
        self.config.write_text(yaml.safe_dump(cfg))
        self.proc = None

    def start(self, *args):
        self.proc = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", str(self.config), "--serve", *args],
                                     cwd=self.dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        return self

    def wait_up(self):
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.proc.communicate()
            try:
                if request(self.sock, {"request": "status"})["state"] != "starting":
                    return self
            except OSError:
                pass
            time.sleep(0.1)
        raise AssertionError("the daemon did not come up")

    def ctl(self, *args):
        r = subprocess.run([os.path.join(BIN, "epneu-ctl"), "--socket", self.sock, *args],
                           capture_output=True, text=True, timeout=TIMEOUT)
        return r

    def status(self):
        return request(self.sock, {"request": "status"})

    def until(self, pred, what):
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            st = self.status()
            if pred(st):
                return st
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}: {st}")

    def stop(self):
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=TIMEOUT)
        self.out, self.err = out, err
        return self.proc.returncode


def request(path, req):
    """A real unix-socket client: one JSON line out, one JSON line back."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(TIMEOUT)
        s.connect(path)
        s.sendall(json.dumps(req).encode() + b"\n")
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path).start().wait_up()
    yield d
    d.stop()


def _cycles_in(path):
    return len(read_cycles(path))


@pytest.mark.slow
def test_start_status_stop_refusals_and_two_experiments(daemon):
    d = daemon
    st = d.status()
    assert st["state"] == "idle" and st["experiment"] is None
    r = d.ctl("status")
    assert r.returncode == 0 and r.stdout.startswith("idle"), r
    # bad overrides are refusals with a reason; nothing changes
    sine = "reference={kind: sine, amplitude: 0.05, omega: 3.0}"
    for bad, word in ((["controller.tf=abc"], "controller.tf"), (["controller.no_such_key=1"], "no_such_key"),
                      (["hal.backend=socketcan"], "hal.backend"),
                      ([sine, "controller.tf=0.01"], "tF = 0.1 s would be feasible"),   # infeasible tF
                      (["reference={kind: constant, value: 0.09}"], "refusing to arm"),
                      (["nodot"], "dotted.key=value")):
        r = d.ctl("start", *[a for b in bad for a in ("--set", b)])
        assert r.returncode == 2, (bad, r)
        assert word in r.stderr and r.stderr.startswith("refused"), (bad, r.stderr)
        assert d.status()["state"] == "idle"
    raw = request(d.sock, {"request": "start", "duration": "ten"})
    assert raw["ok"] is False and "duration" in raw["reason"] and raw["state"] == "idle"
    assert request(d.sock, {"request": "fly"})["ok"] is False
    assert d.ctl("stop").returncode == 2          # nothing to stop
    assert d.ctl("reset").returncode == 2         # nothing to reset

    # experiment 1: until stopped, overrides applied
    r = d.ctl("--json", "start", "--set", "controller.tf=3", "--duration", "0")
    assert r.returncode == 0, r
    e1 = json.loads(r.stdout)
    assert e1["ok"] and e1["experiment"] == "e001" and e1["design"]["tf"] == 3.0 and e1["duration"] == 0.0
    # longer than the 5 s a first cycle may come after its design (the idle loop after it was
    # built when this one armed: it must not count that as its own start delay)
    st = d.until(lambda s: s["experiment"] and s["experiment"]["t"] >= 5.5, "experiment 1 running")
    assert st["state"] == "running" and st["experiment"]["id"] == "e001"
    # start while running: refused, the running experiment goes on
    r = d.ctl("start")
    assert r.returncode == 2 and "running" in r.stderr
    st2 = d.status()
    assert st2["state"] == "running" and st2["experiment"]["id"] == "e001"
    assert st2["experiment"]["t"] >= st["experiment"]["t"]
    r = d.ctl("--json", "stop")
    assert r.returncode == 0, r
    stopped = json.loads(r.stdout)
    assert stopped["stop_reason"] == "stop" and stopped["faults"] == 0
    s1 = json.loads(open(stopped["summary"]).read())
    assert s1["serve"]["experiment"] == "e001" and s1["design"]["tf"] == 3.0
    assert s1["stop_reason"] == "stop" and s1["timing"]["cycles"] == stopped["cycles"] > 0
    st = d.until(lambda s: s["segment"]["kind"] == "idle" and s["segment"]["cycles"] > 50, "idle again")
    assert st["state"] == "idle" and st["fault"] is None, st

    # experiment 2: its own duration, `wait` until it ends
    r = d.ctl("start", "--duration", "0.5")
    assert r.returncode == 0 and r.stdout.startswith("started experiment e002"), r
    r = d.ctl("--json", "wait")
    assert r.returncode == 0, r
    done = json.loads(r.stdout)
    assert done["experiment"] == "e002" and done["stop_reason"] == "duration"
    # two experiments, two MCAPs (names: the start time and the id), each readable on its own
    assert stopped["mcap"] != done["mcap"] and "-e001.mcap" in stopped["mcap"] and "-e002.mcap" in done["mcap"]
    assert _cycles_in(os.path.join(d.dir, stopped["mcap"])) == stopped["cycles"]
    log2 = read_cycles(os.path.join(d.dir, done["mcap"]))
    assert len(log2) == done["cycles"] > 0 and not log2.truncated
    assert log2.metadata["design"]["tf"] == 2.0     # the configured tF: overrides are per experiment
    s2 = json.loads(open(os.path.join(d.dir, done["summary"])).read())
    # 0.5 s on the cycle grid: cycles run + deadlines missed under load
    assert s2["timing"]["cycles"] + s2["timing"]["overruns"] == 500
    assert s2["record"]["messages"] == done["cycles"] and s2["serve"]["transition_in_missed_cycles"] >= 0
    st = d.status()
    assert st["transitions"]["count"] == 4 and st["last"]["experiment"] == "e002"
    # shutdown: exit 0
    assert d.ctl("shutdown").returncode == 0
    assert d.proc.wait(TIMEOUT) == 0


@pytest.mark.slow
def test_socket_mode_stale_socket_and_a_second_daemon(tmp_path):
    d = Daemon(tmp_path)
    # a stale socket file from a daemon that died
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(d.sock)
    stale.close()
    d.start().wait_up()
    try:
        st = os.stat(d.sock)
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660
        assert st.st_gid == os.getegid()
        # a second daemon on the same socket is refused (exit 2, the holder's PID), the first goes on
        r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--serve"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
        assert r.returncode == 2 and f"PID {d.proc.pid}" in r.stderr, r.stderr
        assert d.status()["state"] == "idle"
    finally:
        assert d.stop() == 0
    assert not os.path.exists(d.sock)
    # no daemon: epneu-ctl exits 1
    r = d.ctl("status")
    assert r.returncode == 1 and "no daemon" in r.stderr


@pytest.mark.slow
def test_fault_while_idle_then_reset(tmp_path):
    # the supply fails (p_P reads 0.2 bar) from t = 0.5 s to 2.5 s of the daemon's life
    d = Daemon(tmp_path, {"sim": {"faults": [{"kind": "pressure_fail", "start": 0.5, "duration": 2.0}]}}).start()
    try:
        d.wait_up()
        st = d.until(lambda s: s["state"] == "faulted", "the idle fault")
        assert st["fault"]["kind"] == "pressure_limit"
        r = d.ctl("status")
        assert r.returncode == 3 and "pressure_limit" in r.stdout
        r = d.ctl("start")
        assert r.returncode == 3 and "reset first" in r.stderr
        assert d.status()["state"] == "faulted"
        # reset while the supply is still down: the fault is still there
        before = d.status()["time_s"]
        r = request(d.sock, {"request": "reset"})
        if before < 2.0:
            assert r["ok"] is False and r["state"] == "faulted" and "still there" in r["reason"], r
        # after the failure (the daemon's time on its cycle grid, not the wall clock): reset clears it
        d.until(lambda s: s["time_s"] > 2.7, "the end of the supply failure")
        r = d.ctl("reset")
        assert r.returncode == 0 and "idle" in r.stdout, r
        assert d.status()["state"] == "idle"
        r = d.ctl("start", "--duration", "0.3")
        assert r.returncode == 0, r
        r = d.ctl("wait")
        assert r.returncode == 0, r
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_sigterm_while_running_stops_the_experiment_safely(tmp_path):
    d = Daemon(tmp_path).start().wait_up()
    r = d.ctl("--json", "start", "--duration", "0")
    assert r.returncode == 0, r
    e = json.loads(r.stdout)
    d.until(lambda s: s["experiment"] and s["experiment"]["t"] >= 0.3, "running")
    assert d.stop() == 0, d.err
    s = json.loads(open(os.path.join(tmp_path, e["summary"])).read())
    assert s["stop_reason"] == "SIGTERM" and not s["faults"]
    log = read_cycles(os.path.join(tmp_path, e["mcap"]))
    assert len(log) == s["timing"]["cycles"] > 300 and not log.truncated
    assert "stopped (SIGTERM)" in d.out
    assert not os.path.exists(d.sock)


@pytest.mark.slow
def test_a_fault_in_an_experiment_stops_it_and_the_daemon_idles_faulted(tmp_path):
    # the valves stick at 2 V from t = 12 s of the daemon's life: an experiment started before
    # that diverges and latches; the log is closed and the daemon stays faulted until reset
    # (12 s leaves a loaded machine ample time to start the daemon and arm the experiment)
    d = Daemon(tmp_path, {"sim": {"faults": [{"kind": "valve_stuck", "start": 12.0, "duration": 1.0e6}]}}).start()
    try:
        d.wait_up()
        r = d.ctl("--json", "start", "--duration", "0")
        assert r.returncode == 0, f"the experiment did not start before the fault: {r.stdout} {r.stderr}"
        e = json.loads(r.stdout)
        r = d.ctl("--json", "wait")
        assert r.returncode == 3, r
        res = json.loads(r.stdout)
        assert res["experiment"] == e["experiment"] and res["stop_reason"] == "fault" and res["faults"] >= 1
        st = d.status()
        assert st["state"] == "faulted" and st["fault"]["detail"]["experiment"] == e["experiment"]
        s = json.loads(open(os.path.join(tmp_path, e["summary"])).read())
        assert s["faults"] and s["stop_reason"] == "fault"
        assert read_cycles(os.path.join(tmp_path, e["mcap"])).faults
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_serve_refuses_fast_mode_and_a_plain_run_still_runs_one_experiment(tmp_path):
    d = Daemon(tmp_path)
    r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--serve", "--fast"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 2 and "loop.mode" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    # idle writes 0 V to both valves: a safe value elsewhere is refused before the bench opens
    r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--serve",
                        "--set", "safety.safe_voltage=0.5"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=TIMEOUT)
    assert r.returncode == 2 and "safety.safe_voltage" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not os.path.exists(d.sock)
    # the main job is unchanged: without --serve, one experiment and exit (no socket)
    r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--fast", "--duration", "0.2"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 0 and "200 cycles" in r.stdout, r.stderr
    assert not os.path.exists(d.sock)


@pytest.mark.slow
def test_ready_and_the_watchdog_fed_by_the_idle_loop(tmp_path):
    """A real AF_UNIX datagram socket as systemd's $NOTIFY_SOCKET: READY=1 once the bench is
    open, WATCHDOG=1 from idle cycles (no experiment has run), STATUS= per state, STOPPING=1."""
    import threading

    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(0.2)
    got, stop = [], threading.Event()

    def collect():
        while not stop.is_set():
            try:
                got.append(srv.recv(4096).decode())
            except socket.timeout:
                pass

    th = threading.Thread(target=collect, daemon=True)
    th.start()
    d = Daemon(tmp_path)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="200000")
    d.proc = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--serve"],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        d.wait_up()

        def pings_after(marker):
            lines = [x for m in got for x in m.splitlines()]
            return lines[lines.index(marker) + 1:].count("WATCHDOG=1") if marker in lines else 0

        deadline = time.monotonic() + TIMEOUT
        while pings_after("READY=1") < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pings_after("READY=1") >= 5, got     # idle cycles feed the watchdog
        assert d.status()["last"] is None               # ... with no experiment run yet
        assert d.ctl("start", "--duration", "0.3").returncode == 0
        assert d.ctl("wait").returncode == 0
        assert any("STATUS=running experiment e001" in m for m in got), got
        n = pings_after("STATUS=running experiment e001")
        deadline = time.monotonic() + TIMEOUT
        while pings_after("STATUS=running experiment e001") < n + 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pings_after("STATUS=running experiment e001") >= n + 3, got   # idle again, still fed
    finally:
        assert d.stop() == 0
        stop.set()
        th.join(5)
        srv.close()
    assert any("STOPPING=1" in m for m in got), got

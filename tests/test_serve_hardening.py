"""The serving daemon under attack (issue 25, items 1-5, 9, 10): idle that holds the piston, a
lost log never reported as success, no lockout, no bypass, no leak, no socket stolen, children
that die with the daemon. Real daemons (`epneu-run --serve` in a subprocess on the sim
backend), real unix sockets, the real `epneu-ctl`; the hold itself in simulated time on the
twin. No assert depends on the machine's speed: figures that do are printed (and measured by
scripts/bench-serve), the bounds asserted are generous."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import yaml

from conftest import BIN, ROOT
from test_serve import TIMEOUT, Daemon, request
from epneu_rt import config
from epneu_rt.assemble import build_backend
from epneu_rt.control.hold import flow_gain_ratio, hold_gains, hold_opening
from epneu_rt.runtime.loop import Runtime
from epneu_rt.serve import ControlSocket, idle_controller
from epneu_rt.serve_client import request as client_request


# --- idle: the hold -----------------------------------------------------------------------
def test_hold_opening_is_a_clamped_proportional_law():
    assert hold_opening(0.0, 0.0, 50.0, 2.0, 0.5) == 0.0
    assert hold_opening(1e-3, 0.0, 50.0, 2.0, 0.5) == pytest.approx(-0.05)
    assert hold_opening(-1e-3, 0.01, 50.0, 2.0, 0.5) == pytest.approx(0.05 - 0.02)
    assert hold_opening(1.0, 0.0, 50.0, 2.0, 0.5) == -0.5 and hold_opening(-1.0, 0.0, 50.0, 2.0, 0.5) == 0.5


def _idle_on_the_twin(minutes, idle, config_file="configs/sim.yaml", *sets):
    """The idle segment's loop (the daemon's Runtime and idle controller, supervisor on) in
    simulated time, by default on configs/sim.yaml (30 mV null offset, 20 mV dead band, dry
    friction, F_ext = 500 sin 0.5t)."""
    cfg = config.load(os.path.join(ROOT, config_file), ["loop.mode=fast", f"loop.duration={minutes * 60.0}",
                                                         "safety.on_fault=stay", f"serve.idle={idle}", *sets])
    backend = build_backend(cfg)
    backend.open()
    ctl = idle_controller(cfg)
    rt = Runtime(cfg, backend, ctl)
    plant = backend.world.plant
    ys = []
    rt.progress, rt.progress_every = (lambda k: ys.append(plant.y)), 100     # every 0.1 s
    try:
        rt.run()
    finally:
        backend.close()
    return rt, ys


def _period_mean(ys, i):
    n = int(round(4.0 * math.pi / 0.1))   # one period of F_ext (0.5 rad/s), samples every 0.1 s
    part = ys[i:i + n] if i >= 0 else ys[i - n:i] if i < -1 else ys[-n:]
    return sum(part) / len(part)


@pytest.mark.slow   # ~25-45 s: 3.6 million cycles of the compiled loop on the twin
def test_the_hold_keeps_the_twin_where_it_was_for_an_hour_of_simulated_idle():
    rt, ys = _idle_on_the_twin(60.0, "hold")
    assert rt.sup.faults == [], rt.sup.faults
    assert rt.cycles == 3_600_000
    drift = _period_mean(ys, -1) - _period_mean(ys, 0)
    print(f"\n[idle hold] 1 h of simulated idle on configs/sim.yaml: drift {drift * 1e3:+.3f} mm "
          f"(mean over a load period, first vs last), range {min(ys) * 1e3:.3f} .. {max(ys) * 1e3:.3f} mm")
    assert abs(drift) < 1e-3
    assert max(abs(y - ys[0]) for y in ys) < 5e-3   # the 500 N load moves it, it never runs away


def test_without_the_hold_the_twin_creeps_into_the_stroke_limit():
    """The test above can fail: idle at 0 V (serve.idle: safe_value) on the same twin."""
    rt, ys = _idle_on_the_twin(5.0, "safe_value")
    assert [f[1] for f in rt.sup.faults][:1] == ["stroke_limit"], rt.sup.faults


@pytest.mark.slow
def test_the_holds_gains_follow_the_flow_the_controller_knows():
    """The idealised plant's valve gives ten times the twin's flow per volt: the twin's gains
    there oscillate (a position_jump fault at t = 0.28 s when tried); a tenth of them hold."""
    cfg = config.load(os.path.join(ROOT, "configs/sim.yaml"))
    assert flow_gain_ratio(cfg["controller"]["model"]["psi_plus"], config.PSI_PLUS) == pytest.approx(0.1)
    assert hold_gains(0.1) == pytest.approx((50.0, 2.0)) and hold_gains(1.0) == pytest.approx((5.0, 0.2))
    rt, ys = _idle_on_the_twin(5.0, "hold", "configs/ideal.yaml")
    assert rt.sup.faults == [] and max(abs(y - ys[0]) for y in ys) < 2e-3, rt.sup.faults


# --- the daemon ----------------------------------------------------------------------------
TWIN_IDLE = {
    # the twin's plant, a larger null offset (200 mV, calibrated as 170 mV: 10 mV beyond the
    # dead band left for the hold's feedback) so that a short real-time run shows the creep, no
    # load force; a wider stroke margin (10 mm: the supervisor's limit at 62 mm, no arming
    # beyond 52 mm) so that the creep spends a second between the two
    "plant": {"coulomb_friction": 60.0, "static_friction": 90.0,
              "valve": {"flow_scale": 0.1, "bandwidth_hz": 60.0, "dead_zone": 0.02, "offset": 0.2}},
    "controller": {"compensation": {"valve_offset": 0.17},
                   # the controller's model knows the twin's flow per volt (the hold's gains follow it)
                   "model": yaml.safe_load(open(os.path.join(ROOT, "configs/sim.yaml")))["controller"]["model"]},
    "safety": {"stroke_margin": 0.01},
}


def _twin_daemon(tmp_path, idle, name="d"):
    extra = json.loads(json.dumps(TWIN_IDLE))
    extra["serve"] = {"idle": idle}
    d = Daemon(tmp_path, extra, name=name)
    d.start().wait_up()
    return d


@pytest.mark.slow
def test_the_daemon_holds_the_piston_and_status_says_where_it_is(tmp_path):
    d = _twin_daemon(tmp_path, "hold")
    try:
        first = d.until(lambda s: s.get("bench"), "a first sample")["bench"]
        d.until(lambda s: s["time_s"] > first["t"] + 5.0, "5 s of idle")
        st = d.status()
        b = st["bench"]
        assert st["state"] == "idle" and st["fault"] is None, st
        print(f"\n[idle hold, real time] 200 mV offset (170 mV calibrated): after {b['t'] - first['t']:.1f} s of idle y - y_hold = "
              f"{(b['position'] - b['hold_position']) * 1e3:+.3f} mm, u_P = {b['u_P']:+.4f} V")
        assert b["idle"] == "hold" and abs(b["position"] - b["hold_position"]) < 1e-3, b
        assert set(b) >= {"position", "p_P", "p_N", "u_P", "u_N"} and b["u_N"] == -b["u_P"]
        r = d.ctl("status")
        assert r.returncode == 0 and "y = " in r.stdout and "p_P = " in r.stdout and "u_P = " in r.stdout, r
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_idle_at_the_safe_value_creeps_and_no_experiment_arms_near_the_stop(tmp_path):
    """serve.idle: safe_value, the 200 mV offset: the piston creeps (what the hold prevents);
    once it is within stroke_margin of the limit, a start is refused with the reason."""
    d = _twin_daemon(tmp_path, "safe_value")
    try:
        first = d.until(lambda s: s.get("bench"), "a first sample")["bench"]
        st = d.until(lambda s: s["state"] == "faulted" or abs(s["bench"]["position"]) > 0.0525, "the creep")
        assert st["state"] == "idle", st      # the creep is ~8 mm/s: a second between 52 and 62 mm
        r = request(d.sock, {"request": "start", "duration": 0.2})
        assert r["ok"] is False and "within safety.stroke_margin" in r["reason"] and "\n" not in r["reason"], r
        st = d.until(lambda s: s["state"] == "faulted", "the stroke limit")
        assert st["fault"]["kind"] == "stroke_limit" and st["bench"]["u_P"] == 0.0
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_serve_idle_is_a_configuration_key(tmp_path):
    r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", "configs/sim.yaml", "--print-config"],
                       cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 0 and "idle: hold" in r.stdout and "services: false" in r.stdout, r.stdout[-2000:]
    r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", os.path.join(ROOT, "configs/sim.yaml"), "--serve",
                        "--set", "serve.idle=drift"], cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 2 and "serve.idle" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# --- the truth about the log, limits -------------------------------------------------------
def _child_pids(pid):
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read()
    except OSError:
        return b""


@pytest.mark.slow
def test_a_lost_log_is_exit_4_in_wait_stop_and_status(tmp_path):
    d = Daemon(tmp_path, {"record": {"on_error": "continue"}}).start().wait_up()
    try:
        r = d.ctl("--json", "start", "--duration", "0")
        assert r.returncode == 0, r
        e = json.loads(r.stdout)
        d.until(lambda s: s["experiment"] and s["experiment"]["t"] > 0.3, "running")
        writer = [p for p in _child_pids(d.proc.pid) if b"epneu_rt.record.writer" in _cmdline(p)]
        assert len(writer) == 1
        os.kill(writer[0], signal.SIGKILL)
        d.until(lambda s: s["experiment"] and s["experiment"]["record_failure"], "the failure seen")
        r = d.ctl("status")
        assert r.returncode == 4 and "RECORDING FAILED" in r.stdout, r
        r = d.ctl("stop")
        assert r.returncode == 4 and "LOG INCOMPLETE" in r.stdout, r
        r = d.ctl("--json", "wait")
        assert r.returncode == 4 and json.loads(r.stdout)["log_complete"] is False, r
        assert d.ctl("status").returncode == 4        # idle: the last experiment's log is incomplete
        s = json.loads(open(os.path.join(tmp_path, e["summary"])).read())
        assert s["record"]["lost"] > 0
        # a complete one after it: exit 0 again
        assert d.ctl("start", "--duration", "0.3").returncode == 0
        r = d.ctl("wait")
        assert r.returncode == 0 and "LOG INCOMPLETE" not in r.stdout, r
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_an_experiment_may_only_lower_the_daemons_limits(tmp_path):
    d = Daemon(tmp_path, {"limits": {"u_max": 2.0}}).start().wait_up()
    try:
        r = d.ctl("start", "--set", "limits.u_max=4.67", "--duration", "0.2")
        assert r.returncode == 2 and "limits.u_max" in r.stderr and "only lower" in r.stderr, r
        assert len(r.stderr.strip().splitlines()) == 1
        r = d.ctl("start", "--set", "record.on_error=continue", "--duration", "0.2")
        assert r.returncode == 2 and "record.on_error" in r.stderr, r
        r = d.ctl("--json", "start", "--set", "limits.u_max=1.5", "--duration", "0.2")   # lower: fine
        assert r.returncode == 0, r
        assert d.ctl("wait").returncode == 0
        from epneu_rt.record import read_cycles

        meta = read_cycles(os.path.join(tmp_path, json.loads(r.stdout)["mcap"])).metadata
        assert meta["config"]["limits"]["u_max"] == 1.5        # the experiment ran with its own, lower limit
    finally:
        assert d.stop() == 0


# --- no lockout: the control socket's event loop ------------------------------------------
def _slow_handle(req):
    if isinstance(req, dict) and req.get("request") == "start":
        time.sleep(0.2)                      # a start arms for a while
    return {"ok": True, "state": "idle", "request": req.get("request") if isinstance(req, dict) else None}


def test_the_control_socket_serves_status_and_stop_under_a_flood(tmp_path):
    path = str(tmp_path / "c.sock")
    cs = ControlSocket(path, _slow_handle).open()
    before = threading.active_count()
    try:
        # 500 connections that never send a byte (they used to be 500 threads, 10 s each)
        silent = []
        for _ in range(500):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                s.connect(path)
            except BlockingIOError:
                pass
            silent.append(s)
        # and a flood of starts (each holds a worker 0.2 s): the pools' queues fill, "busy"
        with ThreadPoolExecutor(16) as flood:
            starts = [flood.submit(client_request, path, {"request": "start"}) for _ in range(64)]
            time.sleep(0.2)
            t0 = time.perf_counter()
            st = client_request(path, {"request": "status"})
            t_status = time.perf_counter() - t0
            t0 = time.perf_counter()
            stop = client_request(path, {"request": "stop"})
            t_stop = time.perf_counter() - t0
            assert st["ok"] and st["request"] == "status" and stop["ok"] and stop["request"] == "stop"
            assert threading.active_count() - before <= 0 + 16   # the flood's own threads; the socket's are fixed
            results = []
            for f in starts:
                try:
                    results.append(f.result(timeout=TIMEOUT))
                except Exception as exc:      # Busy after the client's retries: said so
                    results.append(type(exc).__name__)
        print(f"\n[control socket] under 500 silent connections and 64 slow starts: status answered in "
              f"{t_status * 1e3:.1f} ms, stop in {t_stop * 1e3:.1f} ms; starts: "
              f"{sum(1 for r in results if isinstance(r, dict) and r.get('ok'))} ok, "
              f"{sum(1 for r in results if r == 'Busy')} busy")
        assert t_status < 5.0 and t_stop < 5.0          # generous: the figure is printed
        assert all(isinstance(r, dict) or r == "Busy" for r in results), results
        assert cs.threads() == 1 + ControlSocket.WORKERS + ControlSocket.STOP_WORKERS
        for s in silent:
            s.close()
        # 200 concurrent clients: every one answered (none "no daemon")
        with ThreadPoolExecutor(200) as many:
            replies = list(many.map(lambda _: client_request(path, {"request": "status"}), range(200)))
        assert all(r["ok"] for r in replies)
    finally:
        cs.close()
    assert not os.path.exists(path)


@pytest.mark.slow
def test_hostile_requests_get_one_line_replies(tmp_path):
    d = Daemon(tmp_path).start().wait_up()
    try:
        deep = "[" * 30000 + "]" * 30000      # within the 64 kB a request may have
        for raw in (deep, json.dumps({"request": "start", "duration": 10 ** 400}),
                    '{"request": "start", "set": ["controller.tf=' + "9" * 400 + '"]}'):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(TIMEOUT)
                s.connect(d.sock)
                s.sendall(raw.encode() + b"\n")
                buf = b""
                while b"\n" not in buf:
                    chunk = s.recv(65536)
                    if not chunk:
                        break
                    buf += chunk
            r = json.loads(buf)
            print(f"\n[hostile] {raw[:40]!r}...: {r.get('reason')}")
            assert r["ok"] is False and "\n" not in r["reason"] and "Traceback" not in r["reason"], r
        assert d.status()["state"] == "idle"
    finally:
        assert d.stop() == 0
    assert "Traceback" not in d.err, d.err[-3000:]


@pytest.mark.slow
def test_status_against_a_stopped_daemon_gives_up_within_seconds_and_a_closed_pipe_is_quiet(tmp_path):
    d = Daemon(tmp_path).start().wait_up()
    try:
        r = subprocess.run(f"{os.path.join(BIN, 'epneu-ctl')} --socket {d.sock} status | true", shell=True,
                           capture_output=True, text=True, timeout=TIMEOUT)
        assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr
        os.kill(d.proc.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            r = d.ctl("status")
            waited = time.monotonic() - t0
        finally:
            os.kill(d.proc.pid, signal.SIGCONT)
        assert r.returncode == 1 and "did not answer within" in r.stderr, r
        assert waited < 60.0
    finally:
        assert d.stop() == 0


# --- a fault carried from an experiment, the lock files ------------------------------------
@pytest.mark.slow
def test_a_carried_fault_keeps_its_time_and_no_lock_file_stays(tmp_path):
    d = Daemon(tmp_path, {"sim": {"faults": [{"kind": "valve_stuck", "start": 12.0, "duration": 1.0e6}]}}).start()
    try:
        d.wait_up()
        r = d.ctl("--json", "start", "--duration", "0")
        assert r.returncode == 0, r
        r = d.ctl("--json", "wait")
        assert r.returncode == 3, r
        res = json.loads(r.stdout)
        st = d.status()
        assert st["state"] == "faulted"
        assert st["fault"]["t"] == res["fault"]["t"] > 0.0 and st["fault"]["detail"]["experiment"] == res["experiment"]
        r = d.ctl("status")
        print(f"\n[carried fault] {r.stdout.strip()[:200]}")
        assert f"at t = {res['fault']['t']:.3f} s of experiment {res['experiment']}" in r.stdout, r.stdout
        runs = os.path.join(tmp_path, "runs")
        assert [f for f in os.listdir(runs) if f.endswith(".lock") and ".e0" not in f and "-e0" in f] == []
    finally:
        assert d.stop() == 0


# --- item 5: no leak per reset -------------------------------------------------------------
def _rss_kb(pid):
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.mark.slow
def test_resets_do_not_leak(tmp_path):
    """A fault that stays (the supply failed for good): each reset builds a new idle segment,
    which faults again. Each used to keep ~317 kB (a reference cycle, the collector off)."""
    d = Daemon(tmp_path, {"sim": {"faults": [{"kind": "pressure_fail", "start": 0.2, "duration": 1.0e6}]}}).start()
    try:
        d.wait_up()
        d.until(lambda s: s["state"] == "faulted", "the fault")
        for _ in range(20):
            assert request(d.sock, {"request": "reset"})["state"] == "faulted"
        rss0 = _rss_kb(d.proc.pid)
        n = 150
        for _ in range(n):
            r = request(d.sock, {"request": "reset"})
            assert r["ok"] is False and r["state"] == "faulted", r
        grown = _rss_kb(d.proc.pid) - rss0
        print(f"\n[resets] {n} resets: RSS {grown:+d} kB ({grown / n:+.1f} kB each; the leak was ~317 kB each)")
        assert grown < 0.1 * n * 317, grown
    finally:
        assert d.stop() == 0


# --- items 9, 10: the socket is not stolen, children die with the daemon --------------------
@pytest.mark.slow
def test_a_live_socket_is_never_taken_over(tmp_path):
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    d = Daemon(tmp_path)
    other.bind(d.sock)
    other.listen(4)
    try:
        r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--serve"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
        assert r.returncode == 2 and "serve.socket" in r.stderr and "in use" in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.connect(d.sock)                   # still the other program's
    finally:
        other.close()
        os.unlink(d.sock)
    # a live daemon whose lock file was deleted keeps its socket
    d.start().wait_up()
    try:
        os.unlink(os.path.join(tmp_path, f".{os.path.basename(d.sock)}.lock"))
        r = subprocess.run([os.path.join(BIN, "epneu-run"), "--config", str(d.config), "--serve"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
        assert r.returncode == 2 and "in use" in r.stderr, r.stderr
        assert d.status()["state"] == "idle" and d.status()["pid"] == d.proc.pid
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_the_daemons_children_die_with_it(tmp_path):
    d = Daemon(tmp_path).start().wait_up()
    r = d.ctl("start", "--duration", "0")        # a writer too
    assert r.returncode == 0, r
    kids = _child_pids(d.proc.pid)
    grandkids = [g for k in kids for g in _child_pids(k)]
    names = [_cmdline(p) for p in kids]
    assert len(kids) >= 3, names                 # the prediction worker, its resource tracker, the writer (, the bridge)
    os.kill(d.proc.pid, signal.SIGKILL)
    d.proc.wait(TIMEOUT)
    deadline = time.monotonic() + 30.0
    left = kids + grandkids
    while time.monotonic() < deadline:
        left = [p for p in left if os.path.exists(f"/proc/{p}") and b"" != _cmdline(p)]
        if not left:
            break
        time.sleep(0.1)
    assert left == [], [_cmdline(p) for p in left]


# --- item 4: the WebSocket services ---------------------------------------------------------
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")
def test_services_are_off_by_default_and_rate_limited_per_client_when_on(tmp_path):
    from test_serve_live import FoxgloveClient, _live

    d = Daemon(tmp_path).start().wait_up()          # the default: live.services false
    try:
        live = _live(d)
        assert live["services"] is False
        c = FoxgloveClient(live["url"])
        try:
            c.wait(lambda: c.state() == "idle", "the state on /epneu/status")   # the view still shows it
            assert c.services == {} and "services" not in (c.server_info.get("capabilities") or [])
        finally:
            c.close()
    finally:
        assert d.stop() == 0
    d = Daemon(tmp_path, {"live": {"port": 0, "services": "auto"}}, name="on").start().wait_up()
    try:
        c = FoxgloveClient(_live(d)["url"])
        try:
            got = [c.call("/epneu/status", {}, i) for i in range(1, 31)]   # a flood from one client
            limited = [m for kind, m in got if kind == "failure" and "rate limited" in m]
            assert 20 <= len(limited) <= 29 and got[0][0] == "reply", got[:8]
            t0 = time.perf_counter()
            r = d.ctl("status")
            print(f"\n[services] 30 calls from one client: {30 - len(limited)} answered, {len(limited)} rate "
                  f"limited; epneu-ctl status beside it {(time.perf_counter() - t0) * 1e3:.0f} ms (a process)")
            assert r.returncode == 0
        finally:
            c.close()
    finally:
        assert d.stop() == 0
    assert d.err.count("over the limit") == 1, d.err


def test_a_lost_client_is_one_warning_not_one_error_per_queued_message(caplog):
    """The SDK logs an error for every message still queued for a client whose connection
    broke (20 957 lines when 200 stalled clients left): one warning per client. Real records
    through the logger the SDK writes to (measured with 20 stalled raw-socket clients and a
    60 s experiment: 1 931 ERROR lines before, 20 + 1 warnings after)."""
    import logging

    from epneu_rt.record.live import _SdkLog

    sdk = logging.getLogger("foxglove.test-sdk")
    handler = _SdkLog()
    sdk.addHandler(handler)
    sdk.propagate = False
    sdk.setLevel(logging.INFO)      # as LiveView sets the SDK's logger
    try:
        with caplog.at_level(logging.INFO, logger="epneu_rt.record.live"):
            for i in range(1000):
                for client in ("127.0.0.1:5001", "127.0.0.1:5002"):
                    sdk.error("Error sending message to client %s: IO error: Broken pipe (os error 32)", client)
            sdk.error("Error receiving from client 127.0.0.1:5001: IO error: Connection reset by peer (os error 104)")
            sdk.info("outbox for client 127.0.0.1:5003 full")
            sdk.info("outbox for client 127.0.0.1:5003 full")
            sdk.error("something else went wrong")
    finally:
        sdk.removeHandler(handler)
    lines = [r.getMessage() for r in caplog.records if r.name == "epneu_rt.record.live"]
    assert len(lines) == 4, lines
    assert sum("connection lost" in m for m in lines) == 2 and sum("reads too slowly" in m for m in lines) == 1
    assert any("something else went wrong" in m for m in lines)
    assert all(r.levelname == "WARNING" for r in caplog.records if "client" in r.getMessage())

"""The daemon as systemd and an operator see it: sd_notify over a real datagram socket,
SIGKILL loss, the report on a killed log."""
import json
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from conftest import BIN, ROOT
from epneu_rt.record import read_cycles


def _popen(args, env=None):
    return subprocess.Popen([os.path.join(BIN, "epneu-run"), *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


@pytest.mark.slow
def test_notify_ready_watchdog_and_stop_on_stall(tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.05)
    env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="200000")
    summ = tmp_path / "s.json"
    # stall the loop for 0.8 s at t = 1.0; overruns then fault, the daemon stays up (safe state)
    p = _popen(["--duration", "3", "--no-record", "--summary", str(summ),
                "--set", "sim.faults=[{kind: stall, start: 1.0, duration: 0.8}]"], env=env)
    got = []
    t_start = time.monotonic()
    while p.poll() is None and time.monotonic() - t_start < 60:
        try:
            data = srv.recv(4096).decode()
        except socket.timeout:
            continue
        got.append((time.monotonic(), data))
    p.communicate(timeout=30)
    srv.close()
    texts = [d for _, d in got]
    ready = [t for t, d in got if "READY=1" in d]
    pings = [t for t, d in got if d.strip() == "WATCHDOG=1"]
    assert ready, texts
    assert any("STOPPING=1" in d for d in texts)
    assert all(t > ready[0] for t in pings)
    gaps = np.diff(pings)
    # pings every ~100 ms (half of WATCHDOG_USEC) while the loop runs ...
    assert len(pings) >= 10
    assert np.median(gaps) < 0.2
    # ... and none while it is stalled: one gap covers the 0.8 s stall
    assert gaps.max() >= 0.7
    s = json.loads(summ.read_text())
    assert s["faults"][0]["kind"] == "overrun"


@pytest.mark.slow
def test_sigkill_loses_at_most_a_second_and_report_reads_it(tmp_path):
    out = tmp_path / "killed.mcap"
    p = _popen(["--duration", "30", "--output", str(out)])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 5000):
        time.sleep(0.05)
    assert out.exists(), "the daemon did not start recording"
    time.sleep(2.0)
    os.killpg(p.pid, signal.SIGKILL)   # the loop and its writer process
    kill_ns = time.time_ns()
    p.communicate(timeout=10)
    log = read_cycles(str(out))
    assert log.truncated and len(log) > 0
    t = log.column("t")
    assert np.all(np.diff(t) > 0)
    # loop time at the kill, from the wall clock of t = 0 stored in the file
    loop_t = (kill_ns - int(log.metadata["clock"]["t0_unix_ns"])) / 1e9
    assert loop_t > 1.0
    assert loop_t - t[-1] <= 1.0, f"lost {loop_t - t[-1]:.3f} s (last t {t[-1]:.3f} s, killed at {loop_t:.3f} s)"
    rep = subprocess.run([os.path.join(BIN, "epneu-report"), str(out), "--out", str(tmp_path / "rep")],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    for name in ("position.png", "control_pressure.png", "sigma_log.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 1000

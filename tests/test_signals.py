"""A stop signal at any moment (start-up and arming included) leads to the stop path: exit 0,
no traceback, a summary, a readable log when one was started (issue 13, "Signals").

The signal is sent when the daemon's own log says a stage was reached (not after a fixed
time), so the test does not depend on this machine's speed."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from conftest import BIN, ROOT
from epneu_rt.record import read_cycles

STAGES = ["hot path:", "armed:"]


def _run_until(tmp_path, marker: str, sig: int, extra_delay: float = 0.0, *args):
    out, summ = tmp_path / "r.mcap", tmp_path / "s.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "30",
                          "--output", str(out), "--summary", str(summ), *args],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    deadline = time.monotonic() + 120
    for line in p.stderr:
        seen.append(line)
        if marker in line:
            time.sleep(extra_delay)
            p.send_signal(sig)
            break
        assert time.monotonic() < deadline, "".join(seen)
    rest_out, rest_err = p.communicate(timeout=60)
    return p.returncode, "".join(seen) + rest_err, summ, out


# SIGTERM (what systemd sends) at each stage in the default run; SIGINT and SIGHUP with the slow ones
@pytest.mark.parametrize("sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM,
                                 pytest.param(signal.SIGHUP, marks=pytest.mark.slow)])
@pytest.mark.parametrize("marker", STAGES)
def test_stop_signal_at_each_stage(tmp_path, sig, marker):
    rc, err, summ, out = _run_until(tmp_path, marker, sig)
    assert rc == 0, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == signal.Signals(sig).name
    assert s["faults"] == []
    if out.exists():      # a log that was started is a valid, complete MCAP
        log = read_cycles(str(out))
        assert not log.truncated and len(log) == s["timing"]["cycles"] + s["record"]["stop_rows"]
        assert s["record"]["stop_rows"] == (1 if s["timing"]["cycles"] else 0)


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.05, 0.2])
def test_stop_signal_during_set_up(tmp_path, delay):
    """Sent right after the process started (its entry point installs the handlers first
    thing): during configuration, opening the bench, arming, the prediction."""
    out, summ = tmp_path / "r.mcap", tmp_path / "s.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "30",
                          "--output", str(out), "--summary", str(summ)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the interpreter starts before the entry point can install anything (a signal then ends
    # the process the default way, before anything was opened): wait until the kernel shows
    # a handler for SIGHUP (SigCgt in /proc), i.e. the entry point's first statement ran
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with open(f"/proc/{p.pid}/status") as fh:
            caught = int(next(l for l in fh if l.startswith("SigCgt:")).split()[1], 16)
        if caught & (1 << (signal.SIGHUP - 1)):
            break
        time.sleep(0.002)
    time.sleep(delay)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "Traceback" not in err
    assert json.loads(summ.read_text())["stop_reason"] == "SIGTERM"


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.02, 0.1, 0.3])
def test_stop_signal_while_the_recorder_starts(tmp_path, delay):
    rc, err, summ, out = _run_until(tmp_path, "armed:", signal.SIGINT, delay)
    assert rc == 0 and "Traceback" not in err, err
    assert json.loads(summ.read_text())["stop_reason"] == "SIGINT"


@pytest.mark.slow
def test_a_second_signal_changes_nothing(tmp_path):
    out, summ = tmp_path / "r.mcap", tmp_path / "s.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "30",
                          "--output", str(out), "--summary", str(summ)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out.exists() and out.stat().st_size > 0) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0 and "Traceback" not in err, err
    assert json.loads(summ.read_text())["stop_reason"] == "SIGTERM"


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGUSR1, signal.SIGUSR2])
def test_user_signals_do_not_kill_the_daemon(tmp_path, sig):
    out, summ = tmp_path / "r.mcap", tmp_path / "s.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "2",
                          "--output", str(out), "--summary", str(summ)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stderr:
        if "armed:" in line:
            break
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert json.loads(summ.read_text())["stop_reason"] == "duration"
    assert f"{signal.Signals(sig).name} ignored" in err


def test_the_compiled_loop_runs_a_stop_signal_s_handler_within_a_cycle(tmp_path):
    """The compiled cycle runs no Python bytecode, where Python runs pending signal handlers:
    the loop runs them itself once a cycle (PyErr_CheckSignals). An in-process fast run with
    nothing else to run bytecode (no recorder, no notifier; the progress hook only at cycle 0,
    where it writes a marker and removes itself) for 600 s of loop time; another process sends
    SIGTERM once the marker is there: the run ends then, with that reason, not after its 600 s."""
    from epneu_rt import config
    from epneu_rt.assemble import build_backend, build_controller
    from epneu_rt.runtime.loop import Runtime
    from epneu_rt.runtime.signals import StopRequest

    cfg = config.build(config.merge({"loop": {"duration": 600.0, "mode": "fast"}}, {}))
    rt = Runtime(cfg, build_backend(cfg), build_controller(cfg))
    marker = tmp_path / "loop-running"

    def first_cycle(k):
        marker.write_text(str(k))
        rt.progress = None          # from here on the loop runs no bytecode of ours

    rt.progress = first_cycle
    stop = StopRequest().install()
    try:
        stop.attach(rt)
        rt.arm()
        killer = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
            import os, signal, time
            while not os.path.exists({str(marker)!r}):
                time.sleep(0.01)
            time.sleep(0.2)
            os.kill({os.getpid()}, signal.SIGTERM)""")])
        try:
            rt.run()
        finally:
            killer.wait(timeout=120)
            rt.hal.close()
    finally:
        stop.restore()
    assert marker.read_text() == "0"
    assert rt.stop_reason == "SIGTERM" and 0 < rt.cycles < 600_000, (rt.stop_reason, rt.cycles)

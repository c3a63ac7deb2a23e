"""The log's last row shows the final safe write (issue 13), through epneu-run's main (in
this process for the fast runs: conftest's ``epneu_run_here``; the console script for the
realtime run it stops with SIGTERM).

After the last control cycle the loop drives the outputs to the safe value and records one
more row: ``FLAG_SAFE_STOP`` (and ``FLAG_STALE``: no new sample, the last one repeated), u = 0,
u_P = u_N = safety.safe_voltage, the last cycle's time. It is not a cycle (``timing.cycles`` does not count
it; ``record.rows`` and ``record.stop_rows`` do). Checked after a duration end, a SIGTERM in a
realtime run and an injected fault with ``safety.on_fault: exit``; epneu-report names it.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time

import pytest

from conftest import BIN, ROOT
from epneu_rt.record import read_cycles
from epneu_rt.record.fields import FLAG_FAULTED, FLAG_SAFE_STOP, FLAG_STALE


def _check_stop_row(log, s, *, faulted=False):
    flags = log.column("flags").astype(int)
    stop = (flags & FLAG_SAFE_STOP) != 0
    assert stop[-1] and stop.sum() == 1, "one stop row, the last"
    assert s["record"]["stop_rows"] == 1 and s["record"]["rows"] == s["timing"]["cycles"] + 1
    assert len(log) == s["timing"]["cycles"] + 1 == s["record"]["written"]
    last = log.data[-1]
    row = dict(zip(log.names, last))
    assert row["u_P"] == 0.0 and row["u_N"] == 0.0 and row["u"] == 0.0
    # no new sample: the last cycle's repeated, flagged stale
    assert int(row["flags"]) & FLAG_STALE
    for k in ("seq", "y", "y_true", "p_P", "p_N"):
        prev = log.column(k)[-2]
        assert row[k] == prev or (math.isnan(row[k]) and math.isnan(prev)), k   # the nan fault: NaN
    assert math.isfinite(row["compute_us"]) and row["wakeup_us"] == 0.0
    assert row["t"] == log.column("t")[-2]          # the last cycle's time
    assert bool(int(row["flags"]) & FLAG_FAULTED) == faulted
    # the cycle before it is a control cycle
    assert not (flags[-2] & FLAG_SAFE_STOP) and log.column("seq")[-2] >= 0


def test_after_the_duration(tmp_path, epneu_run_here, capsys):
    out, summ = tmp_path / "d.mcap", tmp_path / "d.json"
    r = epneu_run_here("--fast", "--duration", "1", "--output", str(out), "--summary", str(summ))
    assert r.returncode == 0, r.stderr
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "duration" and s["timing"]["cycles"] == 1000
    log = read_cycles(str(out))
    assert not log.truncated
    _check_stop_row(log, s)
    # the control before the stop was not zero: the row shows a change
    assert log.column("u_P")[-2] != 0.0
    from epneu_rt import report   # epneu-report's main, in process (what its console script calls)

    capsys.readouterr()
    assert report.main([str(out), "--out", str(tmp_path / "rep")]) == 0
    printed = capsys.readouterr().out
    assert "1000 cycles" in printed
    assert "the last row is the final safe write at t = 0.999 s: u_P = 0 V, u_N = 0 V" in printed


@pytest.mark.slow
def test_after_sigterm_in_a_realtime_run(tmp_path):
    out, summ = tmp_path / "t.mcap", tmp_path / "t.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "30",
                          "--output", str(out), "--summary", str(summ)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 2000):
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 0, stderr
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "SIGTERM" and s["faults"] == []
    log = read_cycles(str(out))
    assert not log.truncated
    _check_stop_row(log, s)


def test_after_an_injected_fault_with_on_fault_exit(tmp_path, epneu_run_here):
    out, summ = tmp_path / "f.mcap", tmp_path / "f.json"
    r = epneu_run_here("--fast", "--duration", "4", "--output", str(out), "--summary", str(summ),
                  "--set", "safety.on_fault=exit", "--set", "sim.faults=[{kind: nan, start: 1.0}]")
    assert r.returncode == 3, r.stderr
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "fault" and s["timing"]["cycles"] == 1001
    log = read_cycles(str(out))
    _check_stop_row(log, s, faulted=True)
    # the faulted cycle already wrote the safe value; the stop row repeats it, flagged
    assert log.column("u_P")[-2] == 0.0 and int(log.column("flags")[-2]) & FLAG_FAULTED

"""Fault injection in the sim backend: each kind is detected, outputs go to 0 V in the same
cycle, the fault is in the summary and in the MCAP log, and the log stays readable.

The fast runs are ``epneu-run --fast --duration 4 --output X --set sim.faults=[...]`` in this
process (the session, with its real recorder and MCAP writer process, as the console script
runs it: tests/test_session.py holds the two equal); the realtime stall runs the console
script, since a realtime run applies its set-up (SCHED_FIFO, memory locking) to its process."""
import json

import numpy as np
import pytest

from conftest import epneu_run
from epneu_rt import session
from epneu_rt.record.fields import FLAG_FAULTED
from epneu_rt.record import read_cycles

T_FAULT = 3.0

# kind -> (fault entry, expected fault kinds, max detection delay in cycles)
MATRIX = {
    "dropout": ({"duration": 0.5}, {"sensor_stale"}, 6),
    "stuck": ({"duration": 0.5}, {"sensor_stuck"}, 6),
    "spike": ({"duration": 0.01, "value": 0.01}, {"position_jump"}, 1),
    "nan": ({"duration": 0.01}, {"non_finite"}, 1),
    "pressure_fail": ({"duration": 0.5}, {"pressure_limit"}, 1),
    "valve_stuck": ({"duration": 1.0, "value": 2.0}, {"speed_limit", "position_jump", "stroke_limit",
                                                      "estimator_divergence", "saturation_held"}, 100),
}


def fast_run(*sets, duration=4.0, output=None):
    """``epneu-run --fast --duration D [--output F | --no-record] --set ...`` in process:
    (exit code, the summary's JSON, the printed summary)."""
    opts = session.command_line_sets(duration=duration, fast=True, output=output, no_record=output is None)
    s = session.run_experiment(session.ConfigSource(None, (*opts, *sets)).load())
    return s.exit_code(), s.to_json(), session.summary_text(s)


def run_with_fault(tmp_path, kind, extra):
    out = tmp_path / f"{kind}.mcap"
    fault = {"kind": kind, "start": T_FAULT, **extra}
    code, s, _ = fast_run(f"sim.faults=[{json.dumps(fault)}]", output=str(out))
    return code, s, read_cycles(str(out))


@pytest.mark.parametrize("kind", sorted(MATRIX))
def test_fault_detected_and_outputs_safe_in_same_cycle(tmp_path, kind):
    extra, expected, max_delay = MATRIX[kind]
    code, s, log = run_with_fault(tmp_path, kind, extra)
    assert code == 3, s["faults"]                 # a fault latched
    assert s["faults"], "no fault in the summary"
    first = s["faults"][0]
    assert first["kind"] in expected, first
    t = log.column("t")
    flags = log.column("flags").astype(int)
    faulted = (flags & FLAG_FAULTED) != 0
    k_fault = int(np.argmax(faulted))
    assert faulted[k_fault] and not faulted[:k_fault].any()
    assert not faulted[t < T_FAULT - 1e-9].any()  # nothing before the injection
    delay = int(round((t[k_fault] - T_FAULT) * 1000)) + 1   # cycles from injection to detection
    assert 1 <= delay <= max_delay, delay
    # safe state in the detecting cycle and every cycle after it (fault latches)
    assert np.all(log.column("u_P")[k_fault:] == 0.0) and np.all(log.column("u_N")[k_fault:] == 0.0)
    assert faulted[k_fault:].all()
    # the fault is in the log too
    assert log.faults and log.faults[0]["kind"] == first["kind"]
    assert log.faults[0]["t"] == pytest.approx(t[k_fault])
    # the daemon stayed up in the faulted state and kept logging until the end (on_fault: stay)
    assert len(log) == 4001 and not log.truncated     # 4000 cycles and the final safe write


def test_on_fault_exit_stops_the_run(tmp_path):
    code, s, printed = fast_run("safety.on_fault=exit", "sim.faults=[{kind: nan, start: 1.0}]",
                                output=str(tmp_path / "x.mcap"))
    assert code == 3
    assert s["stop_reason"] == "fault" and s["timing"]["cycles"] == 1001
    assert "FAULT" in printed


@pytest.mark.slow
def test_stall_is_detected_as_overrun_in_realtime(tmp_path):
    out, summ = tmp_path / "stall.mcap", tmp_path / "stall.json"
    r = epneu_run("--duration", "1.5", "--output", str(out), "--summary", str(summ),
                  "--set", "sim.faults=[{kind: stall, start: 0.5, duration: 0.1}]",
                  # this VM stalls 10-20 ms by itself now and then: a streak of 50 separates the
                  # injected 100 ms stall from that noise
                  "--set", "loop.overrun_fault_streak=50", timeout=60)
    assert r.returncode == 3, r.stderr
    s = json.loads(summ.read_text())
    assert s["faults"][0]["kind"] == "overrun"
    assert s["faults"][0]["detail"]["missed_cycles"] >= 90
    assert s["timing"]["overruns"] >= 90
    log = read_cycles(str(out))
    flags = log.column("flags").astype(int)
    k = int(np.argmax((flags & FLAG_FAULTED) != 0))
    assert log.column("t")[k] == pytest.approx(0.6, abs=0.02)
    assert np.all(log.column("u_P")[k:] == 0.0)


def test_fault_free_run_has_no_fault(tmp_path):
    code, s, _ = fast_run()
    assert code == 0
    assert s["faults"] == []

"""Timing gaps: a stall of the loop is integrated by the world with the command held (as the
valves hold it), and the estimators and the observer re-synchronise on the first sample
after it instead of integrating a stale error (issue 12, item 4).

The stall is injected in simulated time (`sim.faults` kind `stall` in fast mode: the loop's
clock skips those cycles), so these runs do not depend on this machine's speed; they run in
this process through the session. The real SIGSTOP of a realtime run is a process of its own.
"""
import json
import os
import subprocess

import numpy as np
import pytest

from conftest import ROOT
from epneu_rt import session
from epneu_rt.record import read_cycles


def _stall_run(tmp_path, duration_s, *extra, config="configs/ideal.yaml"):
    """``epneu-run --config C --fast --output F --set sim.faults=[stall] ...`` in this process
    (the session with its real recorder, as the console script runs it): (exit code and the
    problem's line as a CompletedProcess, the summary's JSON, the log read back)."""
    out = tmp_path / "stall.mcap"
    sets = [*session.command_line_sets(fast=True, output=str(out)),
            f"sim.faults=[{{kind: stall, start: 3.0, duration: {duration_s}}}]",
            "loop.overrun_policy=count", *extra]
    configs = (config,) if isinstance(config, str) else tuple(config)
    s = session.run_experiment(session.ConfigSource(tuple(os.path.join(ROOT, c) for c in configs), tuple(sets)).load())
    r = subprocess.CompletedProcess(["epneu-run"], s.exit_code(), "", s.problem() or "")
    return r, s.to_json(), read_cycles(str(out))


@pytest.mark.parametrize("estimator", ["levant", "kalman"])
def test_a_100ms_stall_recovers_within_a_second(tmp_path, estimator):
    r, s, log = _stall_run(tmp_path, 0.1, f"controller.estimator={estimator}")
    assert r.returncode == 0 and s["faults"] == [], r.stderr
    assert s["timing"]["overruns"] == 100
    t, e = log.column("t"), np.abs(log.column("y_true") - log.column("y_ref"))
    assert not ((t > 3.0) & (t < 3.1)).any()                # the stalled cycles did not run
    # recovered within 1 s (before the gap handling: the observer wound up, Delta_hat -50 ->
    # +338, and the piston reached the end stop 0.2 s later)
    assert e[t > 4.1].max() <= 0.5e-3
    # the default (Levant) never leaves 0.5 mm; the Kalman variant peaks at ~1 mm meanwhile
    assert e[(t >= 3.1) & (t <= 4.1)].max() <= (0.5e-3 if estimator == "levant" else 2e-3)
    assert np.abs(log.column("y_true")).max() < 0.045       # nowhere near the end stop
    assert not s["backend"]["end_stop_hit"]


@pytest.mark.parametrize("configs, pushed_off, back_within", [
    # setting G on the exact F_ext (the main job before issue 27 item 3), searched with this stall
    # in its objective: back within 0.5 mm 1 s after (docs/bench_twin.md)
    (("configs/twin.yaml", "configs/twin-tuned.yaml"), 2e-3, 0.5e-3),
    # the main job now (the twin with its load actuator, the loaded force cascade with the notch
    # at the load cylinder's mode): 1.494 mm off in the 0.1 s after, 0.471 mm 1 s after (without
    # the notch 0.686 mm; docs/control.md, "Round 6c")
    (("configs/sim.yaml",), 1e-3, 0.5e-3)])
def test_a_100ms_stall_on_the_bench_twin_recovers_within_a_second(tmp_path, configs, pushed_off, back_within):
    """The bench twin (plant, one period of link delay each way) with a controller of the main
    job. During the stall the valves hold a command of a few volts, so the carriage leaves the
    reference by millimetres; within 1 s of the stall's end it is back within ``back_within``.
    Before: the delayed link handed the pre-stall sample over, the Kalman filter read the jump as
    one period's (v_hat -7.8 m/s) and the speed limit tripped; and with the former searched
    setting ("A", a slow position pole) the error was still 5.6 mm 1 s after
    (docs/bench_twin.md, "The main job")."""
    r, s, log = _stall_run(tmp_path, 0.1, config=configs)
    assert r.returncode == 0 and s["faults"] == [], r.stderr
    assert s["timing"]["overruns"] == 100
    t, e = log.column("t"), np.abs(log.column("y_true") - log.column("y_ref"))
    assert not ((t > 3.0) & (t < 3.1)).any()
    assert e[(t >= 3.1) & (t <= 3.2)].max() > pushed_off    # the stall did push it off
    assert e[t > 4.1].max() <= back_within
    assert np.abs(log.column("y_true")).max() < 0.060       # away from the 72 mm end stop
    assert not s["backend"]["end_stop_hit"]


def test_a_long_stall_on_the_bench_twin_goes_safe_on_the_first_cycle_after_it(tmp_path):
    """The main job stalled for 4 s: the valves hold the command of 3.0 s meanwhile (-0.58 V
    with the notch; a 2 s stall then ends 50 mm off, without a fault), so the carriage reaches
    the end stop during the stall (a stopped loop cannot act; on a bench the
    servo-distributor's own command timeout is the guard, which the twin does not model:
    docs/bench_twin.md, "The main job"). The first cycle after the stall latches the fault and
    writes 0 V, and the log stays readable."""
    r, s, log = _stall_run(tmp_path, 4.0, config="configs/sim.yaml")
    assert r.returncode == 3
    first = s["faults"][0]
    assert first["t"] == pytest.approx(7.0)
    assert s["backend"]["end_stop_hit"]
    t = log.column("t")
    assert (log.column("u_P")[t >= 7.0] == 0.0).all() and (log.column("u_N")[t >= 7.0] == 0.0).all()
    assert not ((t > 3.0) & (t < 7.0)).any() and len(t) == s["record"]["rows"]


def test_a_long_stall_goes_safe_on_the_first_cycle_after_it(tmp_path):
    r, s, log = _stall_run(tmp_path, 2.0)
    assert r.returncode == 3
    first = s["faults"][0]
    assert first["kind"] == "tracking_divergence" and first["t"] == pytest.approx(5.0)
    t = log.column("t")
    after = t >= 5.0
    assert (log.column("u_P")[after] == 0.0).all()
    assert np.abs(log.column("y_true")).max() < 0.070       # faulted before the stroke limit


@pytest.mark.slow
def test_a_real_100ms_sigstop_in_realtime_recovers(tmp_path):
    """The same gap for real: the realtime daemon is stopped for 100 ms (SIGSTOP, SIGCONT),
    as a VM or a debugger stalls it. The loop's clock skips the missed deadlines (policy
    `count`), the sim world integrates the gap with the command held, and the estimators and
    the observer re-synchronise. Nothing here depends on this machine's speed: the gap is
    found in the log, and the checks are on the tracking error after it. On the idealised plant
    only: on the twin the recovery depends on the command held at the stall's moment, which a
    SIGSTOP on a loaded machine does not fix (the twin's stalls are tested in simulated time
    above, at fixed times; docs/bench_twin.md, "The main job", gives the spread)."""
    import os
    import signal
    import subprocess
    import time

    from conftest import BIN, ROOT

    out, summ = tmp_path / "rt.mcap", tmp_path / "s.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "6",
                          "--set", "loop.overrun_policy=count", "--output", str(out), "--summary", str(summ)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen, deadline = [], time.monotonic() + 120
    for line in p.stderr:
        seen.append(line)
        if "armed:" in line:
            break
        assert time.monotonic() < deadline, "".join(seen)
    time.sleep(2.5)                       # past tF = 2 s of the run on an idle machine
    p.send_signal(signal.SIGSTOP)
    time.sleep(0.1)
    p.send_signal(signal.SIGCONT)
    _, err = p.communicate(timeout=120)
    err = "".join(seen) + err
    assert p.returncode == 0, err
    s = json.loads(summ.read_text())
    assert s["faults"] == [], err
    log = read_cycles(str(out))
    t, e = log.column("t"), np.abs(log.column("y_true") - log.column("y_ref"))
    gaps = np.diff(t)
    big = np.flatnonzero(gaps >= 0.09)
    assert big.size, f"no stall seen in the log (largest gap {gaps.max():.3f} s)"
    k = int(big[0])             # the SIGSTOP's gap (loop time never runs ahead of wall time)
    t_gap_end = t[k + 1]
    assert t_gap_end + 1.5 <= t[-1], f"the stall at t = {t_gap_end:.2f} s leaves no second to watch"
    window = (t > t_gap_end + 1.0) & (t <= t_gap_end + 2.5)   # recovered within 1 s, and stays
    assert e[window].max() <= 0.5e-3
    assert np.abs(log.column("y_true")).max() < 0.045        # nowhere near the end stop
    assert not s["backend"]["end_stop_hit"]

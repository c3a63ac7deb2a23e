"""epneu-calibrate (issue 12, item 3; on the one Runtime loop: issue 28 item 2): the fits alone on
synthetic data, the experiment against the bench twin with known valve values (the staircase as the
loop's controller: its MCAP log read back, faults safe in their cycle), the command line end to end (a real YAML file that
``epneu-run --config X --config cal.yaml`` loads), bad input, aborts, and over CAN against the
bench emulator (python-can's virtual bus in lockstep; udp_multicast between two processes).

Accuracy asked: null offset within 2 mV, dead zone within 10 % (a dead zone of 0: within 1 mV).
"""
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from conftest import BIN, ROOT, epneu_run
from epneu_rt import calibrate as C
from epneu_rt import config
from epneu_rt.assemble import build_backend
from epneu_rt.record.fields import FLAG_FAULTED, FLAG_SAFE_STOP
from epneu_rt.record.reader import read_cycles

TWIN = os.path.join(ROOT, "configs", "twin.yaml")


def _calibrate_cli(*args, timeout=300, **kw):
    """epneu-calibrate as a process from the repository; no cycle log unless the test names one
    (``--set record.path=...``: it would go beside --output)."""
    exe = os.path.join(BIN, "epneu-calibrate")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "epneu_rt.calibrate"]
    if not any(str(a).startswith("record.") for a in args):
        args = (*args, "--set", "record.enabled=false")
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kw)


def _check_accuracy(fit, offset, dead_zone):
    assert abs(fit.valve_offset - offset) <= 2e-3, (fit.valve_offset, offset)
    if dead_zone > 0:
        assert abs(fit.valve_dead_zone - dead_zone) <= 0.1 * dead_zone, (fit.valve_dead_zone, dead_zone)
    else:
        assert fit.valve_dead_zone <= 1e-3, fit.valve_dead_zone


# --- the fit alone ------------------------------------------------------------------------------
def _hinge(u, offset, d, kp=1.0, km=1.0):
    u = np.asarray(u)
    x = u + offset
    return np.where(x > d, kp * (x - d), np.where(x < -d, km * (x + d), 0.0))


@pytest.mark.parametrize("offset,d,kp,km", [(0.03, 0.02, 1.0, 1.0), (-0.015, 0.005, 1.0, 1.0),
                                            (-0.015, 0.0, 1.0, 1.0), (0.01, 0.04, 1.3, 0.8)])
def test_fit_recovers_the_band_from_noisy_openings(offset, d, kp, km):
    rng = np.random.default_rng(1)
    u = np.concatenate([[0.0], np.ravel([[a, -a] for a in np.linspace(0.006, 0.12, 20)])])
    e = _hinge(u, offset, d, kp, km) + rng.normal(0.0, 0.7e-3, len(u))    # 0.7 mV: the twin's windows
    fit = C.fit_dead_band(u, e)
    assert abs(fit.valve_offset - offset) < 0.7e-3 and abs(fit.valve_dead_zone - d) < 0.7e-3
    assert fit.k_plus == pytest.approx(kp, rel=0.03) and fit.k_minus == pytest.approx(km, rel=0.03)
    assert fit.u_minus <= fit.u_plus
    # the reported uncertainty is about right: the error within 3 standard errors
    assert abs(fit.valve_offset - offset) < 3 * fit.se_offset + 1e-5
    assert 0 < fit.se_offset < 1e-3 and fit.residual_rms == pytest.approx(0.7e-3, rel=0.35)


def test_fit_exact_data_is_exact():
    u = np.linspace(-0.1, 0.1, 41)
    fit = C.fit_dead_band(u, _hinge(u, 0.0123, 0.0217))
    assert fit.valve_offset == pytest.approx(0.0123, abs=5e-6)
    assert fit.valve_dead_zone == pytest.approx(0.0217, abs=5e-6)


def test_fit_refuses_one_sided_data():
    u = np.linspace(0.0, 0.05, 20)      # offset 0.03, d 0.02: the band is [-0.05, -0.01], no flow below
    with pytest.raises(C.Inconclusive, match="lower side"):
        C.fit_dead_band(u, _hinge(u, 0.03, 0.02))
    with pytest.raises(C.Inconclusive):
        C.fit_dead_band(u, np.zeros_like(u))


def _chamber_data(ue, model, T=0.25, dt=1e-3, moving=True, seed=0):
    """Samples of eq. (1)'s chambers with the opening ``ue`` held and the carriage moving on a
    prescribed path (RK4 at 0.1 ms), with the bench's sensors (300 Pa, 1 um)."""
    rT = model.krT / model.k
    sub = 10
    h = dt / sub

    def path(t):
        return (2e-3 * np.sin(2 * np.pi * 3 * t), 2e-3 * 2 * np.pi * 3 * np.cos(2 * np.pi * 3 * t)) if moving \
            else (0.0, 0.0)

    s = 1.0 if ue >= 0 else -1.0
    psiP, psiN = (model.psi_plus, model.psi_minus) if s > 0 else (model.psi_minus, model.psi_plus)

    def f(t, P, N):
        y, v = path(t)
        VP, VN = model.V0 + model.S * y, model.V0 - model.S * y
        dP = model.krT / VP * (np.polyval(model.phi, P) + np.polyval(psiP, P) * ue - model.S * P * v / rT)
        dN = model.krT / VN * (np.polyval(model.phi, N) - np.polyval(psiN, N) * ue + model.S * N * v / rT)
        return dP, dN

    P, N, t = 5.2e5, 4.8e5, 0.0
    rows = []
    rng = np.random.default_rng(seed)
    for _ in range(int(round(T / dt))):
        y, _v = path(t)
        rows.append((t, np.round(y / 1e-6) * 1e-6, P + rng.normal(0, 300.0), N + rng.normal(0, 300.0)))
        for _ in range(sub):
            a = f(t, P, N)
            b = f(t + h / 2, P + h / 2 * a[0], N + h / 2 * a[1])
            c = f(t + h / 2, P + h / 2 * b[0], N + h / 2 * b[1])
            d = f(t + h, P + h * c[0], N + h * c[1])
            P += h / 6 * (a[0] + 2 * b[0] + 2 * c[0] + d[0])
            N += h / 6 * (a[1] + 2 * b[1] + 2 * c[1] + d[1])
            t += h
    return [np.array(c) for c in zip(*rows)]


@pytest.mark.parametrize("ue", [0.02, -0.035, 0.0])
@pytest.mark.parametrize("moving", [False, True])
def test_opening_from_the_mass_balance_of_both_chambers(ue, moving):
    """The estimate holds whether the carriage is stuck or moving (here +-2 mm at 3 Hz, a volume
    change of 5 %): the mass balance takes the motion out exactly."""
    model = C.ChamberModel.from_config(config.load(TWIN))
    t, y, pP, pN = _chamber_data(ue, model, moving=moving)
    est = C.estimate_opening(t, y, pP, pN, model)
    assert abs(est.value - ue) < 2.5e-3 and abs(est.value - ue) < 4 * est.se
    assert 200 < est.rms_pa < 450          # the residual is the pressure sensors' 300 Pa noise
    assert est.n == len(t)


# --- against the twin (sim backend, simulated time), on the one loop ----------------------------
def _session(sets, friction=False, record=None, **plan):
    """The calibration's session on configs/twin.yaml in simulated time: the Runtime loop with the
    staircase as its controller (``record``: the MCAP log's path, else none)."""
    rec_sets = [f"record.path={record}"] if record else ["record.enabled=false"]
    cfg = config.load(TWIN, ["loop.mode=fast", *rec_sets, *sets])
    p = C.Plan(**plan)
    p.check(cfg)
    return C.CalibrationSession(cfg, p, C.ChamberModel.from_config(cfg), friction=friction), cfg


def _run_twin(sets, **plan):
    s, cfg = _session(sets, **plan)
    run = s.execute()
    assert run.completed and run.fault is None and run.stop_reason == "calibrated", (run.fault, run.stop_reason)
    ctl = run.staircase
    rec = ctl.rec_staircase
    fit, ws = C.fit_staircase(rec, C.ChamberModel.from_config(cfg), s.plan.settle_s)
    return fit, ws, ctl, rec


@pytest.mark.parametrize("offset,dead_zone,load", [
    (0.03, 0.02, True),          # configs/twin.yaml as it is, its 500 sin 0.5t load acting
    (0.03, 0.02, False),
    (-0.015, 0.005, False),
    (-0.015, 0.0, False),
    (0.06, 0.01, True),
])
def test_twin_values_recovered(offset, dead_zone, load):
    sets = [f"plant.valve.offset={offset}", f"plant.valve.dead_zone={dead_zone}"]
    if not load:
        sets.append("disturbance=[]")
    fit, ws, ctl, rec = _run_twin(sets)
    _check_accuracy(fit, offset, dead_zone)
    assert fit.k_plus == pytest.approx(1.0, abs=0.05) and fit.k_minus == pytest.approx(1.0, abs=0.05)
    # short and safe: under 20 s, the carriage within the band, |u| at most the recentring command
    assert rec.t[-1] - rec.t[0] < 20.0
    assert ctl.max_excursion <= ctl.plan.band_m
    assert max(abs(u) for u in rec.u) <= max(ctl.plan.amplitude, ctl.plan.recentre_u)
    assert len(ws) >= 40 and fit.n_above >= 3 and fit.n_below >= 3


def test_twin_without_friction_and_a_slower_valve():
    """No stiction to hold the carriage, a 40 Hz valve and 2 + 2 cycles of delay: the same result."""
    fit, *_ = _run_twin(["disturbance=[]", "plant.coulomb_friction=0", "plant.static_friction=0",
                         "plant.valve.bandwidth_hz=40", "sim.delay_cycles={command: 2, measurement: 2}"])
    _check_accuracy(fit, 0.03, 0.02)


def test_the_tool_does_not_read_the_plants_valve_values():
    """The valve's true values are the simulated world's; the controller's model (and so the tool)
    never sees them: the same experiment with another twin gives another result, and the model
    built from both configurations is the same."""
    a = config.load(TWIN, ["plant.valve.offset=0.01"])
    b = config.load(TWIN, ["plant.valve.offset=0.04"])
    assert C.ChamberModel.from_config(a) == C.ChamberModel.from_config(b)


def _staged(session, on_write):
    """The session's stages with the backend's writes seen by ``on_write(now, u_P, u_N)``."""
    session.build()
    be = session.backend
    real_write = be.write

    def write(u_P, u_N, now, load_force=0.0):
        on_write(now, u_P, u_N)
        real_write(u_P, u_N, now, load_force)

    be.write = write
    try:
        session.arm()
        session.start_recorder()
        session.run()
    finally:
        rec_stats = session.close()
    return session.outcome(rec_stats)


def test_abort_goes_to_zero_volts_in_the_same_cycle(tmp_path):
    """A carriage leaving the band: the loop latches the calibration's fault and writes 0 V in that
    very cycle (the one whose sample broke the band), nothing else after it; the log has the fault."""
    log_path = tmp_path / "cal.mcap"
    s, _cfg = _session([], record=str(log_path), band_m=0.0005)
    writes = []
    run = _staged(s, lambda now, u_P, u_N: writes.append((now, u_P, u_N)))
    ctl = run.staircase
    assert run.fault is not None and run.fault[1] == "calibration_band", run.fault
    assert run.stop_reason == "fault" and not run.completed
    assert s.backend._u == 0.0                    # the sim backend's held command: the safe value
    t_fault = run.fault[0]
    # the sample that broke the band is not recorded (every recorded one is within it); the cycle
    # that read it wrote 0 V
    assert max(abs(y - ctl.y0) for y in ctl.rec.y) <= s.plan.band_m and ctl.max_excursion > s.plan.band_m
    at_fault = [w for w in writes if abs(w[0] - t_fault) < 1e-9]
    assert at_fault == [(pytest.approx(t_fault), 0.0, 0.0)]
    assert all(w[0] <= t_fault + 1e-9 for w in writes)           # no cycle after it
    assert any(w[1] != 0.0 for w in writes[:-1])                 # (the staircase did command before)
    log = read_cycles(str(log_path))
    assert [f["kind"] for f in log.faults][:1] == ["calibration_band"]
    flags = log.column("flags").astype(int)
    assert flags[-2] & FLAG_FAULTED and log.column("u_P")[-2] == 0.0 and log.column("u_N")[-2] == 0.0
    assert flags[-1] & FLAG_SAFE_STOP


def test_a_calibration_run_records_an_mcap_log_read_back(tmp_path):
    """The staircase through the Runtime with record.enabled: the cycle log holds every cycle (then
    the safe stop row), the commands the backend got, the samples the fit used, the plan as the
    design in its metadata; and the fit on it is the one printed."""
    log_path = tmp_path / "cal.mcap"
    s, cfg = _session(["disturbance=[]"], record=str(log_path))
    writes = []
    run = _staged(s, lambda now, u_P, u_N: writes.append((now, u_P, u_N)))
    assert run.completed and run.fault is None and not run.log_incomplete()
    log = read_cycles(str(log_path))
    assert not log.truncated and len(log) == run.cycles + 1 == len(writes) + 1
    assert run.record["messages"] == len(log)
    assert log.metadata["design"]["kind"] == "calibration" and log.metadata["design"]["plan"]["levels"] == 20
    assert log.metadata["config"]["loop"]["mode"] == "fast"
    u_P = log.column("u_P")
    # (the log stores the commands to 16 significant bits: docs/architecture.md)
    assert np.allclose(u_P[:-1], [w[1] for w in writes], rtol=2 ** -15, atol=0.0)
    assert np.array_equal(log.column("u_N")[:-1], -u_P[:-1])
    assert int(log.column("flags")[-1]) & FLAG_SAFE_STOP and u_P[-1] == 0.0
    # the samples the fit read are the logged ones (float32 in the log): each new sample's row
    rec = run.staircase.rec_staircase
    seq = log.column("seq")
    first = np.unique(seq[:-1], return_index=True)[1]
    y_logged = log.column("y")[:-1][np.sort(first)]
    assert len(y_logged) == len(rec.y)
    assert np.allclose(y_logged, rec.y, rtol=2 ** -15, atol=1e-9)
    fit, _ws = C.fit_staircase(rec, C.ChamberModel.from_config(cfg), s.plan.settle_s)
    _check_accuracy(fit, 0.03, 0.02)


@pytest.mark.parametrize("fault,kind", [("stuck", "sensor_stuck"), ("pressure_fail", "pressure_limit")])
def test_a_sensor_fault_during_calibration_is_safe_within_one_cycle(fault, kind):
    """The loop's Supervisor on the calibration's samples: the fault's cycle writes 0 V, no cycle
    after it (the segment ends on a fault whatever safety.on_fault says)."""
    s, _cfg = _session([f"sim.faults=[{{kind: {fault}, start: 2.0, duration: 0.2}}]", "safety.on_fault=stay"])
    writes = []
    run = _staged(s, lambda now, u_P, u_N: writes.append((now, u_P, u_N)))
    assert run.fault is not None and run.fault[1] == kind and not run.completed
    t_fault = run.fault[0]
    assert 2.0 <= t_fault <= 2.1
    assert writes[-1][0] == pytest.approx(t_fault) and writes[-1][1:] == (0.0, 0.0)
    assert any(abs(w[1]) > 0.0 for w in writes if w[0] < t_fault)


# --- the command line ------------------------------------------------------------------------------
@pytest.mark.slow
def test_cli_writes_a_fragment_that_epneu_run_merges(tmp_path):
    out, summ = tmp_path / "cal.yaml", tmp_path / "cal.json"
    log_path = tmp_path / "cal.mcap"
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--output", str(out), "--summary", str(summ),
                       "--set", f"record.path={log_path}")
    assert r.returncode == 0, r.stderr
    log = read_cycles(str(log_path))             # the calibration's cycle log, read back
    assert not log.truncated and log.metadata["design"]["kind"] == "calibration" and not log.faults
    text = out.read_text()
    assert text.startswith("# epneu-calibrate") and "configs/twin.yaml" in text and "2-sigma" in text
    frag = yaml.safe_load(text)
    comp = frag["controller"]["compensation"]
    assert set(frag) == {"controller"} and set(frag["controller"]) == {"compensation"}
    assert set(comp) == {"valve_offset", "valve_dead_zone"}
    assert abs(comp["valve_offset"] - 0.03) <= 2e-3 and abs(comp["valve_dead_zone"] - 0.02) <= 2e-3
    s = json.loads(summ.read_text())
    assert s["fit"]["valve_offset"] == pytest.approx(comp["valve_offset"], abs=1e-6) and len(s["windows"]) >= 40
    # merged by epneu-run over the bench's configuration
    r = epneu_run("--config", "configs/twin.yaml", "--config", str(out), "--print-config")
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load(r.stdout)
    assert cfg["controller"]["compensation"]["valve_offset"] == comp["valve_offset"]
    assert cfg["controller"]["compensation"]["valve_dead_zone"] == comp["valve_dead_zone"]
    assert cfg["plant"]["valve"]["offset"] == 0.03            # the twin's own keys untouched
    assert cfg["controller"]["model"]["psi_plus"] == config.load(TWIN)["controller"]["model"]["psi_plus"]


@pytest.mark.parametrize("args,key", [
    (["--amplitude", "5"], "--amplitude"),
    (["--amplitude", "nan"], "--amplitude"),
    (["--levels", "1"], "--levels"),
    (["--hold", "0.05"], "--hold"),
    (["--band", "0.5"], "--band"),
    (["--set", "controller.tf=-1"], "controller.tf"),
    (["--set", "controller.compensation.valve_dead_zone=-0.01"], "controller.compensation.valve_dead_zone"),
    (["--config", "/nonexistent/cal.yaml"], "--config"),
])
def test_cli_bad_input_exits_2_naming_it(tmp_path, args, key):
    out = tmp_path / "cal.yaml"
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--output", str(out), *args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("epneu-calibrate:")]
    assert len(lines) == 1 and f" {key}:" in lines[0], r.stderr
    assert not out.exists()


def test_cli_output_a_directory_exits_2(tmp_path):
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--output", str(tmp_path))
    assert r.returncode == 2 and "--output" in r.stderr


@pytest.mark.slow
def test_cli_abort_and_inconclusive_exit_3_and_write_nothing(tmp_path):
    out = tmp_path / "cal.yaml"
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--output", str(out), "--band", "0.0005")
    assert r.returncode == 3 and "aborted" in r.stderr and "calibration_band" in r.stderr, r.stderr
    assert not out.exists()
    # +-10 mV never opens the twin's valve below its band (-50..-10 mV): no line on that side
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--output", str(out), "--amplitude", "0.01",
                       "--levels", "5")
    assert r.returncode == 3 and "inconclusive" in r.stderr and "--amplitude" in r.stderr, r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_cli_stop_signal_during_the_experiment(tmp_path):
    """SIGINT in real time: outputs safe, exit 3, nothing written."""
    out = tmp_path / "cal.yaml"
    exe = os.path.join(BIN, "epneu-calibrate")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "epneu_rt.calibrate"]
    p = subprocess.Popen([*cmd, "--config", "configs/twin.yaml", "--set", "loop.overrun_policy=count",
                          "--set", f"record.path={tmp_path / 'cal.mcap'}", "--output", str(out)],
                         cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:
            if "calibration:" in line:
                break
        time.sleep(0.3)
        p.send_signal(signal.SIGINT)
        err = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 3 and "stop" in err, err
    assert not out.exists()
    log = read_cycles(str(tmp_path / "cal.mcap"))     # the log up to the stop, closed properly
    assert not log.truncated and len(log) > 100 and int(log.column("flags")[-1]) & FLAG_SAFE_STOP


# --- several --config files ---------------------------------------------------------------------------
def test_several_config_files_merge_in_order(tmp_path):
    a = tmp_path / "a.yaml"
    b = tmp_path / "sub" / "b.yaml"
    b.parent.mkdir()
    a.write_text("controller: {tf: 3.0, q: [1.0, 2.0, 3.0]}\nsensors: {seed: 4}\ndisturbance:\n"
                 "  - {kind: sine, amplitude: 100.0, omega: 1.0}\n  - {kind: constant, amplitude: 5.0}\n"
                 "record: {path: runs/a.mcap}\n")
    b.write_text("controller: {q: [4.0, 5.0, 6.0], compensation: {valve_offset: 0.01}}\n"
                 "disturbance: [{kind: constant, amplitude: 7.0}]\n")
    cfg = config.load([str(a), str(b)])
    assert cfg["controller"]["tf"] == 3.0                              # kept from a (deep merge)
    assert list(cfg["controller"]["q"]) == [4.0, 5.0, 6.0]             # lists replace
    assert [d["amplitude"] for d in cfg["disturbance"]] == [7.0]
    assert cfg["controller"]["compensation"]["valve_offset"] == 0.01
    assert cfg["sensors"]["seed"] == 4
    assert cfg["_base_dir"] == str(tmp_path)                         # the first file's folder
    # the other order: a's values win
    cfg2 = config.load([str(b), str(a)])
    assert list(cfg2["controller"]["q"]) == [1.0, 2.0, 3.0] and len(cfg2["disturbance"]) == 2
    # one file: as before
    assert config.load([str(a)]) == config.load(str(a))
    # --set still last
    assert config.load([str(a), str(b)], ["controller.tf=4"])["controller"]["tf"] == 4.0


def test_several_config_files_errors_name_the_file(tmp_path):
    a = tmp_path / "a.yaml"
    a.write_text("controller: {tf: 3.0}\n")
    bad = tmp_path / "cal.yaml"
    bad.write_text("controller: {compensation: {valve_offset: 2.0, valve_dead_zonee: 0.01}}\n")
    with pytest.raises(config.ConfigError) as ei:
        config.load([str(a), str(bad)])
    keys = dict(ei.value.errors)
    assert "controller.compensation.valve_offset" in keys and str(bad) in keys["controller.compensation.valve_offset"]
    assert "controller.compensation.valve_dead_zonee" in keys
    r = epneu_run("--config", str(a), "--config", str(bad), "--print-config")
    assert r.returncode == 2 and "controller.compensation.valve_offset" in r.stderr and str(bad) in r.stderr
    r = epneu_run("--config", str(a), "--config", str(tmp_path / "missing.yaml"), "--print-config")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "missing.yaml" in r.stderr


def test_compensation_keys_and_bounds():
    c = config.load()["controller"]["compensation"]
    assert dict(c) == {"valve_offset": 0.0, "valve_dead_zone": 0.0, "coulomb_friction": 0.0,
                       "static_friction": 0.0, "stribeck_velocity": 0.01, "friction_smoothing": 1.0e-3,
                       "friction_velocity": "nominal"}
    for key, value in [("valve_offset", 1.5), ("valve_offset", -1.5), ("valve_dead_zone", -0.001),
                       ("valve_dead_zone", 1.5), ("coulomb_friction", -1.0), ("static_friction", ".inf"),
                       ("stribeck_velocity", -0.1), ("stribeck_velocity", 0.0)]:
        with pytest.raises(config.ConfigError) as ei:
            config.load(None, [f"controller.compensation.{key}={value}"])
        assert ei.value.key == f"controller.compensation.{key}"


# --- over CAN, against the bench emulator -----------------------------------------------------------------
def _can_overrides(tmp_path, can, no_load=False):
    over = {"hal": {"backend": "socketcan"}, "can": can, "record": {"path": str(tmp_path / "cal.mcap")},
            "loop": {"trigger": "sensor_frame", "priority": 0, "lock_memory": False, "trigger_timeout_s": 1.0}}
    if no_load:
        over["disturbance"] = []
    path = tmp_path / "can.yaml"
    path.write_text(yaml.safe_dump(over))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("friction", [False, True])
def test_over_can_virtual_bus_against_the_emulator_in_lockstep(tmp_path, friction):
    """epneu-calibrate's main() on the CAN backend, the twin behind the emulator's frames (lockstep,
    python-can's virtual bus): the same accuracy as on the sim backend; with --friction, the load
    off (the bench procedure), the friction levels too."""
    from epneu_rt.sim.emulator import BenchEmulator

    over = _can_overrides(tmp_path, {"interface": "virtual", "channel": f"calib-{os.getpid()}-{int(friction)}",
                                     "stale_after_s": 0.5, "open_timeout_s": 2.0}, friction)
    cfg = config.load([TWIN, str(over)])
    emu = BenchEmulator(cfg, lockstep=True)
    emu.open()
    stop = []
    th = threading.Thread(target=emu.run, kwargs={"stop": lambda: bool(stop)}, daemon=True)
    th.start()
    out, summ = tmp_path / "cal.yaml", tmp_path / "cal.json"
    try:
        rc = C.main(["--config", TWIN, "--config", str(over), "--output", str(out), "--summary", str(summ),
                     "--quiet", *(["--friction"] if friction else [])])
    finally:
        stop.append(1)
        th.join(5)
        emu.close()
    assert rc == 0
    comp = yaml.safe_load(out.read_text())["controller"]["compensation"]
    assert abs(comp["valve_offset"] - 0.03) <= 2e-3 and abs(comp["valve_dead_zone"] - 0.02) <= 2e-3
    es = emu.summary()
    assert es["command_pairs"] > 10000 and es["bad_commands"] == 0
    assert es["last_u"] == [0.0, 0.0]                 # left at the safe value
    assert json.loads(summ.read_text())["info"]["backend"] == "socketcan"
    log = read_cycles(str(tmp_path / "cal.mcap"))     # the realtime loop's log over CAN
    assert not log.truncated and not log.faults and len(log) > 10000 and log.metadata["run"]["backend"] == "socketcan"
    if friction:
        assert comp["static_friction"] == pytest.approx(90.0, rel=0.03)
        assert comp["coulomb_friction"] == pytest.approx(60.0, rel=0.03)
    else:
        assert "coulomb_friction" not in comp


@pytest.mark.slow
def test_over_can_two_processes_udp_multicast(tmp_path):
    """Both commands as processes: `epneu-emulator --lockstep` and `epneu-calibrate` over
    python-can's udp_multicast bus (a private group and port)."""
    import can

    port = random.randint(20000, 60000)
    group = "239.74.164.%d" % random.randint(10, 250)
    try:
        probe = can.Bus(interface="udp_multicast", channel=group, port=port)
        probe.shutdown()
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"udp_multicast unavailable here: {exc}")
    over = _can_overrides(tmp_path, {"interface": "udp_multicast", "channel": group, "stale_after_s": 2.0,
                                     "open_timeout_s": 20.0, "bus_options": {"port": port}})
    emu = subprocess.Popen([sys.executable, "-m", "epneu_rt.emulate", "--config", TWIN,
                            "--set", "can.interface=udp_multicast", "--set", f"can.channel={group}",
                            "--bus-option", f"port={port}", "--lockstep", "--idle-exit", "3",
                            "--stats", str(tmp_path / "emu.json")],
                           cwd=ROOT, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "cal.yaml"
    try:
        r = _calibrate_cli("--config", TWIN, "--config", str(over), "--output", str(out), "--levels", "12",
                           "--hold", "0.2", timeout=600)
    finally:
        try:
            emu.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            emu.terminate()
            emu.communicate(timeout=10)
    assert r.returncode == 0, r.stderr
    comp = yaml.safe_load(out.read_text())["controller"]["compensation"]
    assert abs(comp["valve_offset"] - 0.03) <= 2e-3 and abs(comp["valve_dead_zone"] - 0.02) <= 2e-3
    stats = json.loads((tmp_path / "emu.json").read_text())
    assert stats["command_pairs"] > 5000 and stats["last_u"] == [0.0, 0.0]


def test_cli_bench_that_cannot_be_opened_exits_1(tmp_path):
    out = tmp_path / "cal.yaml"
    r = _calibrate_cli("--config", "configs/bench.yaml", "--set", "can.channel=epneu-no-such-can9",
                       "--set", "can.open_timeout_s=0.2", "--output", str(out))
    assert r.returncode == 1 and "cannot open the bench" in r.stderr, r.stderr
    assert not out.exists()


# --- friction (--friction) ----------------------------------------------------------------------------
def _run_friction(sets):
    """The staircase, the band's fit between the phases (in the cycle: simulated time), then the
    friction phase, on one loop; the friction fit on its record."""
    s, cfg = _session(sets, friction=True)
    run = s.execute()
    assert run.completed and run.staircase.inconclusive is None, (run.fault, run.staircase.inconclusive)
    ctl = run.staircase
    rec = ctl.rec_friction
    return C.fit_friction(rec, C.ChamberModel.from_config(cfg)), rec, ctl


def _friction_record(model, f_s, f_c, f_ext, rate=100.0, v_slide=0.035, dt=1e-3, repeats=2):
    """A friction phase's record made from its model: per direction s, the drive force
    S (p_P - p_N) rising at ``rate`` N/s through F_ext + s F_s, the carriage at rest until then and
    from there y = rate tau^3 / (6 M) (the onset the fit corrects for), the breakaway span ending on
    the first sample 3 um away; then a slide at ``v_slide`` with M a = 0 = drive - b_v v - F_ext
    - s F_c; then rest. The pressures carry the drive force around 5 bar."""
    rec = C.Record()
    t, y = 0.0, 0.0

    def add(drive, y_now):
        nonlocal t
        rec.t.append(t)
        rec.y.append(y_now)
        rec.p_P.append(5e5 + 0.5 * drive / model.S)
        rec.p_N.append(5e5 - 0.5 * drive / model.S)
        rec.u.append(0.0)
        t += dt

    for _rep in range(repeats):
        for s in (1.0, -1.0):
            level = f_ext + s * f_s
            span = C.Span("breakaway", 0.0, len(rec.t), t0=t, direction=s)
            rec.spans.append(span)
            t_b = t + 0.25
            y_st = y
            while True:
                tau = t - t_b
                drive = level + s * rate * tau
                y_now = y_st + (s * rate * tau ** 3 / (6.0 * model.M) if tau > 0.0 else 0.0)
                add(drive, y_now)
                if abs(y_now - y_st) >= 3e-6:
                    break
            span.i1 = len(rec.t)
            y = rec.y[-1]
            span = C.Span("slide", 0.0, len(rec.t), t0=t, direction=s)
            rec.spans.append(span)
            for _ in range(300):
                y += s * v_slide * dt
                add(f_ext + s * f_c + model.bv * s * v_slide, y)
            span.i1 = len(rec.t)
            rec.spans.append(C.Span("stop", 0.0, len(rec.t), t0=t))
            for _ in range(300):
                add(f_ext, y)
            rec.spans[-1].i1 = len(rec.t)
    return rec


@pytest.mark.parametrize("f_s,f_c,f_ext", [(90.0, 60.0, 0.0), (45.0, 30.0, -150.0), (60.0, 60.0, 20.0)])
def test_friction_fit_alone_on_synthetic_data(f_s, f_c, f_ext):
    """fit_friction on a record made from its own model (no loop, no plant): the breakaway, the
    Coulomb level and the constant load come back (the onset correction exact, the slides' median
    away from the differentiator's edges exact); a load that changes between breakaways is refused."""
    model = C.ChamberModel.from_config(config.load(TWIN))
    ff = C.fit_friction(_friction_record(model, f_s, f_c, f_ext), model)
    assert ff.static_friction == pytest.approx(f_s, abs=0.05)
    assert ff.coulomb_friction == pytest.approx(f_c, abs=1e-6)
    assert ff.external_force == pytest.approx(f_ext, abs=0.05)
    assert len(ff.breakaway) == 4 and ff.n_sliding >= 4 * 250
    rec = _friction_record(model, f_s, f_c, f_ext)
    i = rec.spans[6].i0                 # the second + breakaway: 30 N more load from there
    rec.p_P[i:] = [p + 15.0 / model.S for p in rec.p_P[i:]]
    rec.p_N[i:] = [p - 15.0 / model.S for p in rec.p_N[i:]]
    with pytest.raises(C.Inconclusive):
        C.fit_friction(rec, model)


def _drive(ctl, n, t0=0.0, seq0=0, y=0.0):
    """``n`` cycles of the controller alone on a still carriage (a new sample each cycle)."""
    from hal.base import Measurement

    out = []
    for k in range(n):
        t = t0 + k * 1e-3
        out.append(ctl.step(t, Measurement(t, seq0 + k, y, 5.0e5, 5.0e5)))
    return out


def test_the_band_fit_between_the_phases_on_a_worker_thread_keeps_the_loop_going():
    """Real time (``fit_in_cycle`` False): while the band's fit runs on its thread, each cycle
    commands 0 V (and still checks the band); Python's switch interval is a fifth of a period
    meanwhile (the loop waits for the GIL at most that), restored after; the friction phase then
    starts at the band's centre. Driven cycle by cycle: no clock, no timing."""
    release, seen = threading.Event(), {}

    def fit_between(rec):
        seen["switch"] = sys.getswitchinterval()
        seen["samples"] = len(rec.t)
        release.wait(10.0)
        return 0.010, -0.050                # u+, u-: the centre is -20 mV

    ends = []
    plan = C.Plan(levels=3, hold_s=0.2)
    switch0 = sys.getswitchinterval()
    ctl = C.Staircase(plan, 1000.0, 1.0, friction=True, fit_between=fit_between, fit_in_cycle=False,
                      on_end=ends.append)
    n_stair = int(round((plan.rest_s + 2 * plan.levels * plan.hold_s) * 1000)) + 1
    u = _drive(ctl, n_stair)
    assert max(abs(x) for x in u) == pytest.approx(plan.amplitude) and not ends
    waiting = _drive(ctl, 50, t0=n_stair * 1e-3, seq0=n_stair)
    assert waiting == [0.0] * 50 and seen["samples"] == len(ctl.rec_staircase.t)
    assert seen["switch"] == pytest.approx(0.2e-3) and sys.getswitchinterval() == pytest.approx(0.2e-3)
    release.set()
    k = n_stair + 50
    deadline = time.monotonic() + 60.0      # the thread ends (however slowly); then the friction phase
    while True:
        (u_k,) = _drive(ctl, 1, t0=k * 1e-3, seq0=k)
        k += 1
        if u_k != 0.0 or time.monotonic() > deadline:
            break
        time.sleep(1e-4)
    assert u_k == pytest.approx(-0.020) and ctl.between == (0.010, -0.050)
    assert sys.getswitchinterval() == switch0 and not ends
    assert ctl.rec is ctl.rec_friction and len(ctl.rec_friction.t) >= 1


def test_an_inconclusive_band_fit_between_the_phases_ends_the_run_at_0_v():
    ends = []

    def fit_between(rec):
        raise C.Inconclusive("no flow measured")

    plan = C.Plan(levels=3, hold_s=0.2)
    ctl = C.Staircase(plan, 1000.0, 1.0, friction=True, fit_between=fit_between, on_end=ends.append)
    n_stair = int(round((plan.rest_s + 2 * plan.levels * plan.hold_s) * 1000)) + 1
    _drive(ctl, n_stair)
    assert ends == ["inconclusive"] and ctl.outcome == "inconclusive" and "no flow" in str(ctl.inconclusive)
    assert _drive(ctl, 5, t0=1.0, seq0=10 ** 6) == [0.0] * 5 and ctl.rec_friction is None


@pytest.mark.parametrize("coulomb,static,load", [(60.0, 90.0, 0.0), (30.0, 45.0, -150.0), (60.0, 0.0, 0.0),
                                                 (100.0, 150.0, 80.0)])
def test_friction_levels_of_the_twin(coulomb, static, load):
    """Breakaway each way gives F_ext +- F_s, sliding above 3 Stribeck velocities gives F_c: within
    3 % of the twin's values, and a constant load is told apart from the friction."""
    sets = [f"plant.coulomb_friction={coulomb}", f"plant.static_friction={static}",
            "disturbance=[]" if not load else f"disturbance=[{{kind: constant, amplitude: {load}}}]"]
    ff, rec, ctl = _run_friction(sets)
    f_s = max(static, coulomb)
    assert ff.static_friction == pytest.approx(f_s, rel=0.03)
    assert ff.coulomb_friction == pytest.approx(coulomb, rel=0.03)
    assert ff.external_force == pytest.approx(load, abs=3.0)
    assert ctl.max_excursion <= ctl.plan.band_m and rec.t[-1] - rec.t[0] < 15.0
    assert max(abs(u) for u in rec.u) < 0.6


@pytest.mark.slow
def test_friction_refuses_a_changing_load(tmp_path):
    """The twin's 500 sin 0.5t load moves the drive force between breakaways: exit 3, nothing written
    (the valve part alone, without --friction, works under it: test_twin_values_recovered)."""
    out = tmp_path / "cal.yaml"
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--friction", "--output", str(out))
    assert r.returncode == 3 and "inconclusive" in r.stderr and "load" in r.stderr, r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_cli_friction_keys_merge(tmp_path):
    out = tmp_path / "cal.yaml"
    r = _calibrate_cli("--config", "configs/twin.yaml", "--set", "disturbance=[]", "--fast", "--friction",
                       "--output", str(out))
    assert r.returncode == 0, r.stderr
    comp = yaml.safe_load(out.read_text())["controller"]["compensation"]
    assert set(comp) == {"valve_offset", "valve_dead_zone", "coulomb_friction", "static_friction"}
    assert comp["static_friction"] == pytest.approx(90.0, rel=0.03)
    assert comp["coulomb_friction"] == pytest.approx(60.0, rel=0.03)
    assert "breakaway drive forces" in out.read_text()
    r = epneu_run("--config", "configs/twin.yaml", "--config", str(out), "--print-config")
    assert r.returncode == 0, r.stderr
    merged = yaml.safe_load(r.stdout)["controller"]["compensation"]
    assert merged["coulomb_friction"] == comp["coulomb_friction"] and merged["stribeck_velocity"] == 0.01   # not identified: the default


@pytest.mark.parametrize("fault,kind", [("nan", "non_finite"), ("dropout", "sensor_stale"),
                                        ("stuck", "sensor_stuck"), ("pressure_fail", "pressure_limit"),
                                        ("spike", "position_jump")])
def test_injected_sensor_faults_abort_with_the_daemons_checks(tmp_path, fault, kind):
    """The daemon's supervisor checks every sample (sim.faults at t = 2 s): the fault named, exit 3,
    nothing written. Without them a frozen sensor (``stuck``) gave a wrong calibration quietly."""
    out, log_path = tmp_path / "cal.yaml", tmp_path / "cal.mcap"
    r = _calibrate_cli("--config", "configs/twin.yaml", "--fast", "--output", str(out),
                       "--set", f"sim.faults=[{{kind: {fault}, start: 2.0, duration: 0.2}}]",
                       "--set", f"record.path={log_path}")
    assert r.returncode == 3 and f": {kind}:" in r.stderr, r.stderr
    t_abort = float(r.stderr.split("aborted at t = ")[1].split(" s:")[0])
    assert 1.99 <= t_abort <= 2.1      # within a few cycles of the fault (a dropout: 5 stale ones)
    assert not out.exists()
    # the run's log, as epneu-run's: the fault, and the safe value from the faulted cycle on
    log = read_cycles(str(log_path))
    assert log.faults[0]["kind"] == kind and log.faults[0]["t"] == pytest.approx(t_abort, abs=1e-3)
    faulted = (log.column("flags").astype(int) & FLAG_FAULTED) != 0
    assert faulted.any() and np.all(log.column("u_P")[faulted] == 0.0) and np.all(log.column("u_N")[faulted] == 0.0)
    assert not faulted[:-1][log.column("t")[:-1] < t_abort - 1e-9].any()


def test_limits_u_max_caps_every_command():
    """limits.u_max below the recentring command: every command written stays within it (and the
    valve's values still come out, the load off: the staircase is below it; with the twin's
    500 N sine a 0.15 V recentring cannot hold the carriage and the run aborts, safely)."""
    s, cfg = _session(["limits.u_max=0.15", "disturbance=[]"])
    seen = []
    run = _staged(s, lambda now, u_P, u_N: seen.append(max(abs(u_P), abs(u_N))))
    assert run.completed
    rec = run.staircase.rec_staircase
    assert max(seen) == pytest.approx(0.15) and any(sp.kind == "recentre" for sp in rec.spans)
    fit, _ws = C.fit_staircase(rec, C.ChamberModel.from_config(cfg), s.plan.settle_s)
    _check_accuracy(fit, 0.03, 0.02)


def test_cli_log_defaults_beside_the_output_not_over_the_last_run(tmp_path):
    """With no record.path on the command line the calibration's log is --output's name with
    .mcap: a calibration never overwrites the last experiment's runs/run.mcap."""
    exe = os.path.join(BIN, "epneu-calibrate")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "epneu_rt.calibrate"]
    p = subprocess.run([*cmd, "--config", TWIN, "--fast", "--levels", "4", "--hold", "0.15",
                        "--output", "cal.yaml"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "cal.yaml").exists() and not (tmp_path / "runs").exists()
    log = read_cycles(str(tmp_path / "cal.mcap"))
    assert not log.truncated and len(log) > 100


# --- friction on a loaded bench (issue 24: the family's benches with the load cylinder) -------------
def test_friction_fit_keeps_a_repeatable_sliding_level_above_the_breakaway():
    """A loaded bench's slide carries the load PID's drag on top of the seals: sliding above the
    breakaway (here 120 N over 100 N, beyond the old 1.1 F_s + 2 N bound) comes back as it was
    measured when the four slides agree; a changing load is still refused (the repeats' check)."""
    model = C.ChamberModel.from_config(config.load(TWIN))
    ff = C.fit_friction(_friction_record(model, 100.0, 120.0, 0.0), model)
    assert ff.static_friction == pytest.approx(100.0, abs=0.05)
    assert ff.coulomb_friction == pytest.approx(120.0, abs=1e-6)
    assert ff.slide_speed == 0.03
    rec = _friction_record(model, 100.0, 120.0, 0.0)
    sl = rec.spans[7]                   # the second + slide alone: 30 N more over it
    assert sl.kind == "slide" and sl.direction > 0
    rec.p_P[sl.i0:sl.i1] = [p + 15.0 / model.S for p in rec.p_P[sl.i0:sl.i1]]
    rec.p_N[sl.i0:sl.i1] = [p - 15.0 / model.S for p in rec.p_N[sl.i0:sl.i1]]
    with pytest.raises(C.Inconclusive, match="not one Coulomb level"):
        C.fit_friction(rec, model)


@pytest.mark.parametrize("v_slide", [0.02, 0.016])
def test_friction_fit_reads_a_slow_slide_on_its_plateau(v_slide):
    """Slides that never reach min_speed (0.03 m/s: a loaded bench's drag holds them slower) are
    read above 0.8 of the slowest one's top speed: the Coulomb level comes back exactly."""
    model = C.ChamberModel.from_config(config.load(TWIN))
    ff = C.fit_friction(_friction_record(model, 90.0, 70.0, 0.0, v_slide=v_slide), model)
    assert ff.slide_speed == pytest.approx(0.8 * v_slide, rel=0.05)   # the top speed: the differentiator at its edges
    assert ff.coulomb_friction == pytest.approx(70.0, abs=1e-6)
    assert ff.static_friction == pytest.approx(90.0, abs=0.05)


def test_friction_fit_refuses_a_slide_below_half_min_speed():
    model = C.ChamberModel.from_config(config.load(TWIN))
    with pytest.raises(C.Inconclusive, match="a slide stayed below 0.015 m/s"):
        C.fit_friction(_friction_record(model, 90.0, 70.0, 0.0, v_slide=0.012), model)


@pytest.mark.parametrize("coulomb,static", [(76.7, 86.0), (70.4, 64.0)])
def test_friction_on_the_loaded_twin_where_the_old_checks_refused(coulomb, static):
    """Two of the bench family's loaded benches (the load cylinder under its PID, 15 N of seals) that
    the calibration used to refuse (12: sliding 126 N over a 101 N breakaway; 0: the slides at
    24 mm/s): the breakaway is the seals' (the bench's + the load's 15 N) within 1 N, the sliding
    level is the seals' Coulomb plus the load PID's drag (above it, and repeatable)."""
    sets = [f"plant.coulomb_friction={coulomb}", f"plant.static_friction={static}", "disturbance=[]",
            "plant.load_actuator={kind: pid_cylinder}"]
    ff, rec, ctl = _run_friction(sets)
    seals = float(config.load(TWIN, sets)["plant"]["load_actuator"]["seal_friction"])
    assert ff.static_friction == pytest.approx(max(coulomb, static) + seals, abs=1.0)
    assert ff.coulomb_friction > coulomb + seals
    assert max(ff.sliding) - min(map(abs, ff.sliding)) < 2.0 and min(ff.sliding) < 0.0

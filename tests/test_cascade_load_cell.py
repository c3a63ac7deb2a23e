"""The measured load force in the force cascade (``controller.cascade.load_force: measured``,
docs/control.md "Round 6a") and the load cell's noise (``sensors.load_force_noise``)."""
from __future__ import annotations

import concurrent.futures
import json
import math
import os
import statistics

import pytest

from conftest import epneu_run
from epneu_rt import config
from epneu_rt.control.controller import build_controller
from epneu_rt.control.kalman import KalmanEstimator
from epneu_rt.sim.sensors import SensorModel
from hal.base import Measurement

MEASURED = ("controller.cascade.load_force=measured", "sensors.load_force_noise=2.0")
# the main job's cascade as it is on main (explicitly: a proposal may switch configs/sim.yaml)
ESTIMATE = ("controller.cascade.load_force=estimate", "sensors.load_force_noise=0.0")


# --- the load cell's noise ---------------------------------------------------------------------
def _sensors(**kw):
    s = dict(config.load("configs/sim.yaml", ["sensors.load_force_noise=0.0"], typed=False)["sensors"])
    s.update(kw)
    return SensorModel(s)


def test_the_load_cells_noise_has_its_deviation_and_leaves_the_other_readings_alone():
    exact = _sensors()
    assert exact.load_reading(123.4) == 123.4                   # the default: exact
    noisy = _sensors(load_force_noise=2.0)
    draws = [noisy.load_reading(100.0) - 100.0 for _ in range(20000)]
    assert abs(statistics.fmean(draws)) < 0.05
    assert statistics.pstdev(draws) == pytest.approx(2.0, rel=0.03)
    assert math.isnan(noisy.load_reading(math.nan))            # no load cell: still none
    # its generator is its own: the pressure noise is the same numbers with or without it
    from epneu_rt.sim.world import world_from_config

    cfg = config.load("configs/sim.yaml", ["sensors.load_force_noise=0.0"], typed=False)
    cfg_n = config.load("configs/sim.yaml", ["sensors.load_force_noise=2.0"], typed=False)
    w, wn = world_from_config(cfg), world_from_config(cfg_n)
    w.reset()
    wn.reset()
    for k in range(50):
        a, b = w.sample(k), wn.sample(k)
        assert (a.position, a.p_P, a.p_N) == (b.position, b.p_P, b.p_N)
        assert a.load_force != b.load_force and abs(a.load_force - b.load_force) < 10.0
        w.advance(1e-3, 0.0)
        wn.advance(1e-3, 0.0)


@pytest.mark.parametrize("setting, key", [("sensors.load_force_noise=-1", "sensors.load_force_noise"),
                                          ("controller.cascade.load_force=cell", "controller.cascade.load_force"),
                                          ("controller.cascade.load_force_filter_hz=0", "controller.cascade.load_force_filter_hz")])
def test_a_bad_value_exits_2_naming_the_key(setting, key):
    r = epneu_run("--config", "configs/sim.yaml", "--set", setting, "--print-config")
    assert r.returncode == 2
    assert key in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_print_config_shows_the_new_keys_with_their_defaults():
    r = epneu_run("--print-config")          # the embedded defaults
    assert r.returncode == 0
    assert "load_force: estimate" in r.stdout
    assert "load_force_filter_hz: 30.0" in r.stdout
    assert "load_force_noise: 0.0" in r.stdout


# --- the Kalman's known input ------------------------------------------------------------------
def _kalman():
    return KalmanEstimator(mass=4.0, friction=50.0, area=0.0045, period=1e-3, q_force_rate=1.279276e8,
                           q_pneumatic=2.524429e8, r_position=1.344176e-6, r_pressure=300.0)


def test_a_known_input_of_zero_is_the_plain_step_bit_for_bit():
    a, b = _kalman(), _kalman()
    m = Measurement(0.0, 0, 0.001, 5.2e5, 4.9e5)
    a.reset(m)
    b.reset(m)
    for k in range(300):
        m = Measurement(k * 1e-3, k, 0.001 + 1e-6 * (k % 5), 5.2e5 + 30.0 * (k % 3), 4.9e5)
        assert a.step(m, 1e-3) == b.step_known(m, 1e-3, 0.0)
        assert (a.force, a.pneumatic_force, a.force_rate) == (b.force, b.pneumatic_force, b.force_rate)


def test_with_the_load_known_the_force_state_estimates_the_rest():
    """A piston held still by a pneumatic force P against a load L and 40 N of something the
    model misses: the force state ends at P - L (= 40 N), the whole force at P; the plain filter's
    at P."""
    est, plain = _kalman(), _kalman()
    P, L = 300.0, 260.0
    p_P = 5.0e5 + P / 0.0045
    m = Measurement(0.0, 0, 0.0, p_P, 5.0e5)
    est.reset(m)
    plain.reset(m)
    est.take_known(L)
    assert est.force == pytest.approx(P - L)
    for k in range(2000):
        m = Measurement(k * 1e-3, k, 0.0, p_P, 5.0e5)
        _y, v, a = est.step_known(m, 1e-3, L)
        plain.step(m, 1e-3)
    assert est.force == pytest.approx(P - L, abs=1e-6)
    assert plain.force == pytest.approx(P, abs=1e-6)
    assert abs(v) < 1e-9 and abs(a) < 1e-6


# --- the cascade's option ----------------------------------------------------------------------
def _controller(*sets):
    return build_controller(config.load("configs/sim.yaml", [*ESTIMATE, *sets], typed=False))


def _m(k, y, p_P, p_N, load):
    return Measurement(k * 1e-3, k, y, p_P, p_N, math.nan, math.nan, y, load)


def test_without_a_load_reading_the_option_falls_back_to_the_estimate_bit_for_bit_and_no_fault():
    """No load cell on the bench (NaN every cycle): `measured` is `estimate` to the bit."""
    est, meas = _controller(), _controller("controller.cascade.load_force=measured")
    p_P, p_N = 5.0e5 + 10.0 / 0.0045, 5.0e5
    for c in (est, meas):
        c.arm(0.0, _m(0, 0.0, p_P, p_N, math.nan))
    assert meas.load_measured and meas.F_meas_lp == 0.0
    for k in range(1, 600):
        y = 1e-6 * round(2e4 * math.sin(0.003 * k)) * 1e-0
        args = (k * 1e-3, _m(k, y, p_P + 500.0 * math.sin(0.05 * k), p_N, math.nan))
        assert est.step(*args) == meas.step(*args)
        assert est.F_hat == meas.F_hat and est.P_d == meas.P_d


def test_the_reading_enters_p_d_through_its_filter_and_is_held_when_it_goes():
    meas = _controller("controller.cascade.load_force=measured")
    p_P, p_N = 5.0e5 + 100.0 / 0.0045, 5.0e5
    meas.arm(0.0, _m(0, 0.0, p_P, p_N, 100.0))
    assert meas.F_meas_lp == 100.0 and meas.estimator.force == pytest.approx(0.0, abs=1e-9)
    g = meas.load_gain
    assert g == pytest.approx(1.0 - math.exp(-2.0 * math.pi * 30.0 * 1e-3))
    meas.step(1e-3, _m(1, 0.0, p_P, p_N, 200.0))
    assert meas.F_meas_lp == pytest.approx(100.0 + g * 100.0)
    assert meas.F_hat == pytest.approx(meas.estimator.force + meas.F_meas_lp)
    held = meas.F_meas_lp
    u = meas.step(2e-3, _m(2, 0.0, p_P, p_N, math.nan))      # the reading lost: held, no fault
    assert meas.F_meas_lp == held and math.isfinite(u)


def _run(tmp, name, *sets, duration=6.0):
    path = os.path.join(tmp, f"{name}.json")
    extra = [a for s in (*ESTIMATE, *sets) for a in ("--set", s)]
    r = epneu_run("--config", "configs/sim.yaml", "--fast", "--no-record", "--quiet", "--summary", path,
                  "--set", f"loop.duration={duration}", *extra, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    with open(path) as fh:
        return json.load(fh)


def test_with_load_force_estimate_the_load_cells_settings_change_nothing(tmp_path):
    """`estimate` (the default) never reads the load cell: its noise and filter leave the run
    bit for bit (the recorded figures to the last digit)."""
    a = _run(str(tmp_path), "a", duration=3.0)
    b = _run(str(tmp_path), "b", "sensors.load_force_noise=2.0", "controller.cascade.load_force_filter_hz=5.0",
             duration=3.0)
    assert a["tracking"] == b["tracking"] and a["control"] == b["control"]


# the +150 N step of issue 24's table as research/control-targets runs it on the main job (the
# exact force on the carriage: load not commanded, load_actuator ideal; supervisor off)
STEP = ("load.enabled=false", "plant.load_actuator.kind=ideal", "safety.enabled=false",
        'disturbance=[{kind: sine, amplitude: 500.0, omega: 0.5}, {kind: step, amplitude: 150.0, at: 4.0}]')


# 200 N at 2 Hz added to the load's reference (the daemon commands it through the vendor PID)
TWO_HZ = ("safety.enabled=false",
          'disturbance=[{kind: sine, amplitude: 500.0, omega: 0.5}, {kind: sine, amplitude: 200.0, omega: 12.566370614359172}]')


@pytest.mark.slow
def test_the_measured_load_takes_the_150_n_step_and_the_2_hz_load_down(tmp_path):
    """Measured (docs/control.md "Round 6a", the load cell with 2 N of noise): +150 N peak
    2.458 -> 2.334 mm (the 10 V bound of rule 4 is 2.29 mm), 200 N at 2 Hz 2.769 -> 2.240 mm;
    asserted with half the gain as margin."""
    tmp = str(tmp_path)
    # on the main job as round 6a measured it, without the notch (round 6c) it took later
    no_notch = "controller.cascade.notch_hz=0"
    runs = [("est", no_notch, *STEP), ("meas", no_notch, *STEP, *MEASURED), ("est2", no_notch, *TWO_HZ),
            ("meas2", no_notch, *TWO_HZ, *MEASURED)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        est, meas, est2, meas2 = pool.map(lambda s: _run(tmp, *s, duration=10.0), runs)
    peak = lambda r: r["tracking"]["max_abs_sigma_after_tf"]     # noqa: E731 (the step's peak: tF = 2 s)
    assert peak(est) == pytest.approx(2.458e-3, abs=2e-6)        # the main job, as issue 24 round 6a quotes it
    assert peak(meas) < peak(est) - 0.06e-3
    assert peak(est2) == pytest.approx(2.769e-3, abs=2e-6)
    assert peak(meas2) < peak(est2) - 0.25e-3
    for r in (est, meas, est2, meas2):
        assert r["faults"] == [] and r["tracking"]["max_abs_sigma"] < 0.03


# --- over CAN: the load cell's frame is optional ----------------------------------------------
@pytest.mark.parametrize("load_frames", [False, True])
def test_over_can_the_option_reads_the_load_frame_or_falls_back_without_it(load_frames):
    """Real parts: python-can's ``virtual`` bus, the bench emulator (the sim plant; with
    ``load.enabled`` its load node sends the EPNEU_LOAD_SENSOR frame, 0.1 N a bit) and the
    daemon's SocketCanBackend, stepped in lockstep; the main job's cascade with `measured` and
    with `estimate` on the same readings. Without the load node every reading's load_force is
    NaN and `measured` is `estimate` to the bit, nothing faults; with it the reading is the
    frame's force and the two differ."""
    import itertools as it

    from epneu_rt.assemble import socketcan_backend
    from epneu_rt.sim.emulator import BenchEmulator

    channel = f"loadcell-{os.getpid()}-{int(load_frames)}"
    bench = config.build({"hal": {"backend": "socketcan"},
                          "can": {"interface": "virtual", "channel": channel, "stale_after_s": 0.5,
                                  "open_timeout_s": 0.0},
                          "load": {"enabled": load_frames},
                          "plant": {"load_actuator": {"kind": "pid_cylinder" if load_frames else "ideal"}}})
    est, meas = _controller(), _controller("controller.cascade.load_force=measured")
    emu = BenchEmulator(bench, lockstep=True, resend_s=10.0)
    emu.open()
    be = socketcan_backend(bench)
    try:
        emu.send_sample()
        be.open()
        emu.resend()
        be.safe_state()
        m0 = be.read(0.0)
        assert emu.step_lockstep(1.0)
        for c in (est, meas):
            c.arm(0.0, m0)
        same, readings = True, []
        for k in it.count(1):
            if k > 300:
                break
            assert be.wait_for_sample(1.0)
            m = be.read(k * 1e-3)
            readings.append(m.load_force)
            u_e, u_m = est.step(k * 1e-3, m), meas.step(k * 1e-3, m)
            same = same and u_e == u_m
            assert math.isfinite(u_m)
            if load_frames:
                be.write(u_m, -u_m, k * 1e-3, 50.0)
            else:
                be.write(u_m, -u_m, k * 1e-3)
            assert emu.step_lockstep(1.0)
        if load_frames:
            assert all(math.isfinite(f) for f in readings) and max(readings) > 10.0
            assert all(abs(10.0 * f - round(10.0 * f)) < 1e-6 for f in readings)   # the frame's 0.1 N
            assert not same and meas.F_meas_lp > 10.0
        else:
            assert all(math.isnan(f) for f in readings)
            assert same and meas.F_meas_lp == 0.0
        assert be.stats()["faults"] == 0 and be.fault_kind == "none"
    finally:
        be.close()
        emu.close()

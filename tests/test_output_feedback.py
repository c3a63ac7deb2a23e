"""Issue #7 acceptance: the ISMC loop with realistic sensors through ``epneu-run --fast``,
a +-20 % mass/friction mismatch case, and the Kalman estimator's unit tests."""
import json
import math

import pytest

from epneu_rt import config
from epneu_rt.errors import DesignError
from epneu_rt.control.kalman import KalmanEstimator, bench
from epneu_rt.sim.sensors import SensorModel
from epneu_rt.sim.world import plant_from_config
from hal.base import Measurement

CONSTANT = "reference={kind: constant, value: 0.04}"


def _run(run_cli, tmp_path, *sets, duration=10.0):
    summ = tmp_path / "summary.json"
    args = ["--fast", "--quiet", "--no-record", "--duration", str(duration), "--summary", str(summ)]
    for s in sets:
        args += ["--set", s]
    p = run_cli(*args)
    assert p.returncode == 0, p.stderr + p.stdout
    return json.loads(summ.read_text())


def _diverged(s):
    """Non-finite, or an error beyond the initial 40 mm (the piston heading for its stops)."""
    big = s["tracking"]["max_abs_sigma"]
    return big is None or not math.isfinite(big) or big > 0.045


@pytest.mark.slow
def test_realistic_sensors_default_is_the_realistic_scenario(run_cli, tmp_path):
    p = run_cli("--print-config")
    cfg = config.yaml_load(p.stdout)
    assert cfg["sensors"]["ideal"] is False
    assert cfg["sensors"]["position_resolution"] == pytest.approx(1e-6)
    assert cfg["sensors"]["pressure_noise"] == pytest.approx(300.0)
    assert cfg["disturbance"] == [{"kind": "sine", "amplitude": 500.0, "omega": 0.5, "phase": 0.0}]


@pytest.mark.slow
@pytest.mark.parametrize("ref,tf", [("sine", 2.0), ("constant", 5.0)])
def test_acceptance_realistic_case(run_cli, tmp_path, ref, tf):
    sets = [f"controller.tf={tf}"] + ([CONSTANT] if ref == "constant" else [])
    s = _run(run_cli, tmp_path, *sets)
    tr, c = s["tracking"], s["control"]
    assert not s["faults"]
    assert not _diverged(s)
    assert c["max_abs_u"] <= 10.0
    assert tr["sigma_at_tf"] <= 0.5e-3
    assert tr["max_abs_sigma_after_tf"] <= 0.5e-3
    assert tr["sigma_at_half_tf"] >= 2e-3          # convergence still shaped by tF


@pytest.mark.slow
def test_acceptance_mass_friction_mismatch(run_cli, tmp_path):
    s = _run(run_cli, tmp_path, "controller.tf=2.0", "controller.model.mass=4.08",
             "controller.model.friction=40.0")
    assert not s["faults"]
    assert not _diverged(s)
    assert s["tracking"]["max_abs_sigma_after_tf"] <= 2e-3


# --- Kalman estimator ---------------------------------------------------------------
def _cfg(**kalman):
    over = {"controller": {"estimator": "kalman"}}
    if kalman:
        over["controller"]["kalman"] = kalman
    return config.build(over)


def test_kalman_converges_on_simulated_plant():
    """Open loop, a chirp-like input: estimates follow the true v, a and F."""
    cfg = _cfg()
    plant = plant_from_config(cfg)
    sensors = SensorModel(cfg["sensors"])
    est = KalmanEstimator(cfg)
    est.reset(sensors.sample(plant, 0))
    dt = 1e-3
    errs_v, errs_a, errs_f = [], [], []
    for k in range(3000):
        t = k * dt
        m = sensors.sample(plant, k)
        y, v, a = est.step(m, dt)
        F = plant.disturbance.force(plant.t)
        a_true = plant.model.acceleration(plant.v, plant.p_P, plant.p_N, F)
        if t > 1.0:
            errs_v.append(abs(v - plant.v))
            errs_a.append(abs(a - a_true))
            errs_f.append(abs(est.force - F))
        plant.advance(dt, 0.05 * math.sin(3.0 * t))
    assert max(errs_v) < 2e-3          # m/s (true v up to ~0.1 m/s)
    assert sum(errs_a) / len(errs_a) < 0.2   # m/s^2
    assert max(errs_f) < 20.0          # N, against |F| up to 500 N


def test_kalman_is_cheap():
    assert bench(n=5000) < 50.0         # us per step; ~2 us measured


def test_kalman_runs_in_closed_loop():
    from epneu_rt.simulate import simulate

    r = simulate(_cfg(), 4.0)
    assert not r.diverged
    assert r.tracking["max_abs_sigma_after_tf"] < 0.5e-3


@pytest.mark.parametrize("kw", [dict(q_force_rate=0.0), dict(r_position=-1.0), dict(r_pressure=float("nan")),
                                dict(q_pneumatic=0.0), dict(mass=0.0)])
def test_kalman_rejects_bad_parameters(kw):
    base = dict(mass=3.4, friction=50.0, area=0.0045, period=1e-3, q_force_rate=1e6, q_pneumatic=1e5,
                r_position=1e-6, r_pressure=300.0)
    base.update(kw)
    with pytest.raises(DesignError):
        KalmanEstimator(**base)


def test_kalman_config_is_validated():
    from epneu_rt.errors import ConfigError

    with pytest.raises(ConfigError):
        config.build({"controller": {"estimator": "kalman", "kalman": {"r_position": 0.0}}})


def test_kalman_reset_needs_finite_measurement():
    est = KalmanEstimator(_cfg())
    with pytest.raises(DesignError):
        est.reset(Measurement(0.0, 0, 0.0, float("nan"), 5e5))

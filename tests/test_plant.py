"""Simulated world: integrator accuracy, end stops, pressure bounds, sensors, the sim backend."""
import math

import numpy as np
import pytest

from epneu_rt import config
from epneu_rt.sim.plant import Disturbance
from epneu_rt.sim.sensors import SensorModel
from epneu_rt.sim.world import plant_from_config
from epneu_rt.simulate import simulate
from epneu_rt.assemble import build_backend
from hal import backend_class
from hal.sim import SimBackend


def test_rk4_substeps_error_negligible():
    """Closed loop over 10 s: the default sub-steps against 64 differ by far less than 1 um."""
    base = config.build({"sensors": {"ideal": True}})
    fine = config.build({"sensors": {"ideal": True}, "sim": {"substeps": 64}})
    a, b = simulate(base, 10.0), simulate(fine, 10.0)
    dy = np.abs(a.col("y_true") - b.col("y_true")).max()
    dp = np.abs(a.col("p_P") - b.col("p_P")).max()
    assert dy < 1e-9, dy     # m
    assert dp < 1e-2, dp     # Pa


def test_open_loop_step_matches_fine_integration():
    cfg = config.build({"disturbance": [{"kind": "constant", "amplitude": 50.0}]})
    coarse = plant_from_config(cfg)
    fine = plant_from_config(config.merge(cfg, {"sim": {"substeps": 200}}))
    for p in (coarse, fine):
        for _ in range(300):
            p.advance(1e-3, 0.05)
    assert coarse.y == pytest.approx(fine.y, abs=1e-9)
    assert coarse.p_P == pytest.approx(fine.p_P, rel=1e-9)


def test_initial_state_is_u0_equilibrium_and_at_rest():
    p = plant_from_config(config.build({"disturbance": []}))
    assert p.y == 0.0 and p.v == 0.0 and p.p_P == p.p_N
    assert p.model.phi(p.p_P) == pytest.approx(0.0, abs=1e-15)
    p.advance(0.5, 0.0)
    assert abs(p.y) < 1e-9 and abs(p.v) < 1e-9


def test_end_stop_and_pressure_bounds():
    p = plant_from_config(config.build({"disturbance": []}))
    for _ in range(2000):
        p.advance(1e-3, 5.0)   # full valve opening: the piston runs into the stop
    assert p.y == pytest.approx(0.072) and p.v == 0.0 and p.at_stop
    params = p.model.params
    assert params.exhaust_pressure <= p.p_N <= p.p_P <= params.supply_pressure
    assert all(math.isfinite(x) for x in (p.y, p.v, p.p_P, p.p_N))


def test_disturbance_terms_sum():
    d = Disturbance([{"kind": "sine", "amplitude": 500.0, "omega": 0.5, "phase": 0.0},
                     {"kind": "step", "amplitude": 100.0, "at": 1.0},
                     {"kind": "constant", "amplitude": -20.0}])
    assert d.force(0.0) == pytest.approx(-20.0)
    assert d.force(2.0) == pytest.approx(500 * math.sin(1.0) + 80.0)
    assert d.rate(0.0) == pytest.approx(250.0)


def test_sensor_model_quantises_and_adds_seeded_noise():
    p = plant_from_config(config.build())
    p.y = 0.0123456789
    s = SensorModel({"ideal": False, "position_resolution": 1e-6, "pressure_noise": 300.0, "seed": 3,
                     "position_offset": 0.0, "pressure_offset": 0.0, "load_force_noise": 0.0})
    ms = [s.sample(p, k) for k in range(2000)]
    assert ms[0].position == pytest.approx(0.012346, abs=1e-12)
    assert math.isnan(ms[0].velocity) and math.isnan(ms[0].acceleration)
    noise = np.array([m.p_P - p.p_P for m in ms])
    assert abs(noise.mean()) < 30 and noise.std() == pytest.approx(300.0, rel=0.1)
    s2 = SensorModel({"ideal": False, "position_resolution": 1e-6, "pressure_noise": 300.0, "seed": 3,
                     "position_offset": 0.0, "pressure_offset": 0.0, "load_force_noise": 0.0})
    assert s2.sample(p, 0).p_P == ms[0].p_P
    ideal = SensorModel({"ideal": True, "position_resolution": 1e-6, "pressure_noise": 300.0, "seed": 3,
                     "position_offset": 0.0, "pressure_offset": 0.0, "load_force_noise": 0.0})
    m = ideal.sample(p, 0)
    assert m.position == p.y and m.p_P == p.p_P and m.acceleration == p.acceleration()


def test_sim_backend_contract():
    cfg = config.build()
    assert backend_class("sim") is SimBackend
    with build_backend(cfg) as b:
        assert isinstance(b, SimBackend)
        m0 = b.read(0.0)
        b.write(0.1, -0.1, 0.0)
        m1 = b.read(0.001)
        assert m1.seq == m0.seq + 1 and m1.t == pytest.approx(0.001)
        b.safe_state()
        assert b._u == 0.0
        b.write(0.2, -0.2, 0.001)
        b.read(0.005)   # advances several periods with the held command (overrun case)
        assert b.world.t == pytest.approx(0.005)
    assert b.stats()["commands"] == 2


def test_unknown_backend_is_a_config_error():
    from hal import HalConfigError
    with pytest.raises(HalConfigError, match="unknown backend"):
        backend_class("ethercat")

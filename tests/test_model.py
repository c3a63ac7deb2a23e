"""Bench model: eq. (1), the corrected jerk decomposition, flow polynomials, sign-consistent inversion."""
import math
import random

import pytest

from epneu_rt import config
from epneu_rt.control.model import BenchModel, BenchParams, solve_input
from epneu_rt.sim.plant import Disturbance


@pytest.fixture(scope="module")
def model():
    return BenchModel(BenchParams.from_config(config.build()["plant"]))


def _states(n, seed=1):
    rng = random.Random(seed)
    for _ in range(n):
        yield (rng.uniform(-0.06, 0.06), rng.uniform(-0.5, 0.5), rng.uniform(1.5e5, 6.5e5),
               rng.uniform(1.5e5, 6.5e5), rng.uniform(0.05, 3.0) * rng.choice((-1, 1)), rng.uniform(0, 12))


def _jerk_fd(model, y, v, pP, pN, u, t, dist, h=1e-6):
    """d/dt of the plant's acceleration along eq. (1), central finite difference."""
    def acc_at(dt):
        dy, dv, dpP, dpN = model.derivatives(y, v, pP, pN, u, dist.force(t))
        return model.acceleration(v + dt * dv, pP + dt * dpP, pN + dt * dpN, dist.force(t + dt))
    return (acc_at(h) - acc_at(-h)) / (2 * h)


def test_psi_phi_delta_equal_plant_jerk(model):
    """sigma''' = Psi + Phi(sign u) u + Delta (corrected eq. 3) at random states, both signs of u."""
    dist = Disturbance([{"kind": "sine", "amplitude": 500.0, "omega": 0.5, "phase": 0.0}])
    signs = set()
    for y, v, pP, pN, u, t in _states(200):
        jerk = _jerk_fd(model, y, v, pP, pN, u, t, dist)
        psi, phi_p, phi_n = model.psi_phi(y, v, pP, pN, jerk_ref=0.0)
        lhs = psi + (phi_p if u >= 0 else phi_n) * u + model.delta(dist.force(t), dist.rate(t))
        assert lhs == pytest.approx(jerk, rel=1e-6, abs=1e-6 * max(1.0, abs(psi))), (y, v, pP, pN, u)
        assert jerk == pytest.approx(model.jerk(y, v, pP, pN, u, dist.force(t), dist.rate(t)), rel=1e-6)
        signs.add(u > 0)
    assert signs == {True, False}


def test_psi_contains_minus_third_derivative_of_reference(model):
    psi0, _, _ = model.psi_phi(0.01, 0.1, 5e5, 4e5, jerk_ref=0.0)
    psi1, _, _ = model.psi_phi(0.01, 0.1, 5e5, 4e5, jerk_ref=0.7)
    assert psi1 == pytest.approx(psi0 - 0.7)


def test_psi_with_estimated_acceleration_leaves_only_force_rate(model):
    """With the true acceleration in Psi the remaining disturbance is -dF/dt / M."""
    dist = Disturbance([{"kind": "sine", "amplitude": 500.0, "omega": 0.5, "phase": 0.3}])
    for y, v, pP, pN, u, t in _states(50, seed=2):
        F = dist.force(t)
        a = model.acceleration(v, pP, pN, F)
        psi, phi_p, phi_n = model.psi_phi(y, v, pP, pN, 0.0, accel=a)
        lhs = psi + (phi_p if u >= 0 else phi_n) * u - dist.rate(t) / model.M
        assert lhs == pytest.approx(model.jerk(y, v, pP, pN, u, F, dist.rate(t)), rel=1e-9, abs=1e-9)


def test_flow_polynomials_roots_from_notes(model):
    from scipy.optimize import brentq
    assert model.equilibrium_pressure() / 1e5 == pytest.approx(5.0157, abs=5e-4)
    assert brentq(model.psi_plus, 6e5, 8e5) / 1e5 == pytest.approx(7.226, abs=5e-3)
    assert brentq(model.psi_minus, 0.5e5, 2e5) / 1e5 == pytest.approx(0.9245, abs=5e-4)
    # scaled from the Siconos model's form: C/(krT) = 1.3244e-3
    assert config.SICONOS_C / (1.2 * 287 * 293) == pytest.approx(1.3244e-3, rel=1e-4)


def test_phi_positive_in_operating_range(model):
    for p in (1.0e5, 3e5, 5e5, 7e5):
        _, phi_p, phi_n = model.psi_phi(0.0, 0.0, p, p, 0.0)
        assert phi_p > 0 and phi_n > 0


def test_solve_input_sign_consistent(model):
    psi, phi_p, phi_n = model.psi_phi(0.0, 0.0, 5e5, 5e5, 0.0)
    for ubar in (-500.0, -1.0, 0.0, 1.0, 500.0):
        u = solve_input(psi, phi_p, phi_n, ubar)
        phi = phi_p if u >= 0 else phi_n
        assert psi + phi * u == pytest.approx(ubar, abs=1e-9)
    # both branches inconsistent (Phi(+) < 0 and Phi(-) < 0 cannot give the sign) -> 0
    assert solve_input(0.0, -1.0, -1.0, 5.0) == 0.0


def test_derivatives_match_eq1_by_hand(model):
    p = model.params
    y, v, pP, pN, u, F = 0.01, 0.2, 4e5, 3e5, 0.5, 100.0
    dy, dv, dpP, dpN = model.derivatives(y, v, pP, pN, u, F)
    krT = p.polytropic * p.gas_constant * p.temperature
    VP, VN = p.half_volume + p.area * y, p.half_volume - p.area * y
    assert dy == v
    assert dv == pytest.approx((p.area * (pP - pN) - p.friction * v - F) / p.mass)
    assert dpP == pytest.approx(krT / VP * (model.phi(pP) + model.psi_plus(pP) * u
                                            - p.area / (p.gas_constant * p.temperature) * pP * v))
    assert dpN == pytest.approx(krT / VN * (model.phi(pN) - model.psi_minus(pN) * u
                                            + p.area / (p.gas_constant * p.temperature) * pN * v))


def test_psi_phi_hot_path_is_bit_identical_to_the_reference_form(model):
    """psi_phi writes the polynomials out (the cycle's form); psi_phi_reference reads like eq. (3)."""
    rng = random.Random(7)
    for y, v, pP, pN, _, _ in _states(500, seed=3):
        jerk_ref = rng.uniform(-0.05, 0.05)
        for accel in (None, rng.uniform(-20.0, 20.0)):
            assert model.psi_phi(y, v, pP, pN, jerk_ref, accel) == model.psi_phi_reference(y, v, pP, pN, jerk_ref, accel)

"""Closed loop (pure simulation): the paper's scenario with exact states, 1 ms ZOH."""
import pytest

from epneu_rt import config
from epneu_rt.simulate import simulate

CASES = [(tf, ref) for tf in (2.0, 3.0, 4.0, 5.0) for ref in ("sine", "constant")]
REFS = {"sine": {"kind": "sine", "amplitude": 0.04, "omega": 1.0},
        "constant": {"kind": "constant", "value": 0.04}}
F_PAPER = [{"kind": "sine", "amplitude": 500.0, "omega": 0.5}]


def cfg_for(tf, ref, **over):
    base = {"controller": {"tf": tf}, "reference": REFS[ref], "disturbance": F_PAPER,
            "sensors": {"ideal": True}}
    return config.build(config.merge(base, over))


@pytest.mark.parametrize("tf, ref", CASES)
def test_exact_states_eight_cases(tf, ref):
    r = simulate(cfg_for(tf, ref), duration=10.0)
    tr, c = r.tracking, r.control
    assert not r.diverged
    assert tr["sigma_at_tf"] <= 1e-4
    assert tr["max_abs_sigma_after_tf"] <= 2e-4
    assert tr["sigma_at_half_tf"] >= 2e-3      # convergence shaped by tF, not reached early
    assert c["max_abs_u"] <= 10.0
    assert r.design["x0"] == ([0.0, -0.04, 0.0] if ref == "sine" else [-0.04, 0.0, 0.0])


def test_paper_law_as_printed_converges_without_disturbance():
    cfg = config.load("configs/paper.yaml", ["disturbance=[]"])
    r = simulate(cfg, duration=4.0)
    assert r.tracking["sigma_at_tf"] <= 1e-3
    # the initial co-state is the paper's
    assert [round(v, 4) for v in r.design["delta0"]] == [0.9079, 0.8989, 0.2791]


def test_paper_law_as_printed_does_not_track_under_paper_disturbance():
    """Documented in docs/control.md: Q = I is too soft for the observer's residual."""
    r = simulate(config.load("configs/paper.yaml"), duration=4.0)
    assert r.tracking["sigma_at_tf"] > 1e-3


def test_ism_sign_tracks_with_more_control_variation():
    a = simulate(cfg_for(2.0, "sine"), duration=6.0)
    b = simulate(cfg_for(2.0, "sine", controller={"kind": "ism_sign"}), duration=6.0)
    assert b.tracking["max_abs_sigma_after_tf"] <= 5e-4
    assert b.control["total_variation_u"] > 5 * a.control["total_variation_u"]


def test_realistic_sensors_default_case():
    cfg = config.build({"controller": {"tf": 2.0}})  # defaults: sensors.ideal false
    assert cfg["sensors"]["ideal"] is False
    r = simulate(cfg, duration=6.0)
    assert not r.diverged
    assert r.tracking["sigma_at_tf"] <= 5e-4
    assert r.tracking["max_abs_sigma_after_tf"] <= 5e-4


def test_saturation_limits_u():
    r = simulate(cfg_for(2.0, "sine", limits={"u_max": 0.05}, safety={"enabled": False}), duration=2.0)
    assert r.control["max_abs_u"] <= 0.05 + 1e-12
    assert r.control["saturated_fraction"] > 0


def test_controller_model_mismatch_is_applied():
    a = simulate(cfg_for(2.0, "sine"), duration=3.0)
    b = simulate(cfg_for(2.0, "sine", controller={"model": {"mass": 4.08, "friction": 40.0}}), duration=3.0)
    assert a.control["total_variation_u"] != b.control["total_variation_u"]
    assert b.tracking["max_abs_sigma_after_tf"] <= 2e-3


def test_simulation_is_deterministic_with_seeded_noise():
    cfg = config.build({"loop": {"duration": 1.0}})
    a, b = simulate(cfg), simulate(cfg)
    assert (a.data == b.data).all()
    c = simulate(config.build({"loop": {"duration": 1.0}, "sensors": {"seed": 7}}))
    assert not (a.data == c.data).all()

"""research/loaded_loop.py: its linear cascade against epneu-rt's own ForceCascade stepped with
small signals, and its loaded plant against the sim backend's twin with the load cylinder."""
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
import pytest

import loaded_loop as ll
import loop_analysis as la

ROOT = Path(__file__).resolve().parents[2]
T = 1e-3
LOADED_CASCADE = [str(ROOT / "configs" / n) for n in
                  ("sim.yaml", "twin-load.yaml", "twin-cascade.yaml", "twin-load-cascade.yaml")]


def _cfg(*sets):
    from epneu_rt import config

    return config.load(LOADED_CASCADE, list(sets))


@pytest.mark.parametrize("notch", [False, True])
def test_the_linear_cascade_is_the_real_controller_for_small_signals(notch):
    """The loaded cascade (friction values 0: no flip, a reversal is not small-signal; reference
    0 so the desired motion is at rest) stepped by epneu_rt itself about the operating point,
    against cascade_controller(); with the notch (controller.cascade.notch_hz, round 6c) too."""
    from hal.base import Measurement
    from epneu_rt.control.controller import build_controller
    from epneu_rt.control.shaping import notch_coefficients

    sets = ["reference={kind: constant, value: 0.0}", "controller.compensation.coulomb_friction=0",
            "controller.compensation.static_friction=0"]
    sets += (["controller.cascade.notch_hz=30.1", "controller.cascade.notch_width=1.2",
              "controller.cascade.notch_depth=0.35"] if notch else ["controller.cascade.notch_hz=0"])
    cfg = _cfg(*sets)
    b = la.bench_from_config(cfg)
    op = la.operating_point(b)
    C = ll.cascade_controller(ll.cascade_gains_from_config(cfg, op),
                              notch_coefficients(30.1, 1.2, 0.35, T) if notch else None)
    ctl = build_controller(cfg)
    ctl.arm(0.0, Measurement(0.0, 0, op.y, op.p_P, op.p_N))
    rng = np.random.default_rng(3)
    n = 400
    dm = np.column_stack([1e-7 * rng.standard_normal(n).cumsum(), 20.0 * rng.standard_normal(n),
                          20.0 * rng.standard_normal(n)])
    u_real = np.array([ctl.step(k * T, Measurement(k * T, k, op.y + dm[k, 0], op.p_P + dm[k, 1],
                                                   op.p_N + dm[k, 2])) for k in range(n)])
    x = np.zeros(C.nstates)
    u_lin = np.empty(n)
    for k in range(n):
        u_lin[k] = (C.C @ x + C.D @ dm[k])[0]
        x = C.A @ x + C.B @ dm[k]
    assert np.abs(u_real).max() > 1e-3              # the test drove something
    assert np.abs(u_real - u_lin).max() <= 1e-3 * np.abs(u_real).max()


def _plant_error(*extra):
    """Max relative error of plant_discrete_loaded() against the sim backend's plant with
    plant.load_actuator pid_cylinder (friction and the rod's seals off, ideal sensors, no link
    delay) under a small random command: (position, pressure difference)."""
    from epneu_rt.assemble import build_backend

    cfg = _cfg("plant.coulomb_friction=0", "plant.static_friction=0", "plant.valve.dead_zone=0",
               "plant.valve.offset=0", "plant.load_actuator.seal_friction=0", "sim.delay_cycles.command=0",
               "sim.delay_cycles.measurement=0", "sensors.ideal=true", "disturbance=[]", "load.enabled=false",
               *extra)
    b = la.bench_from_config(cfg)
    op = la.operating_point(b)
    P = ll.plant_discrete_loaded(b, op, ll.load_bench(cfg))
    world = build_backend(cfg).world
    world.reset()
    plant = world.plant
    n = 300
    u = 1e-2 * np.random.default_rng(5).standard_normal(n)
    y_real, y_lin = np.empty((n, 3)), np.empty((n, 3))
    x = np.zeros(P.nstates)
    for k in range(n):
        y_real[k] = (plant.y, plant.p_P, plant.p_N)
        world.advance(T, u[k])
        y_lin[k] = P.C @ x
        x = P.A @ x + (P.B @ [u[k], 0.0]).ravel()
    d = y_real - np.array([op.y, op.p_P, op.p_N])
    assert np.abs(d[:, 0]).max() > 1e-7 and np.abs(d[:, 1] - d[:, 2]).max() > 1.0   # it moved
    dp_real, dp_lin = d[:, 1] - d[:, 2], y_lin[:, 1] - y_lin[:, 2]
    return (np.abs(d[:, 0] - y_lin[:, 0]).max() / np.abs(d[:, 0]).max(),
            np.abs(dp_real - dp_lin).max() / np.abs(dp_real).max())


def test_the_loaded_linear_plant_is_the_twin_with_its_load_cylinder_for_small_signals():
    """Without the load cylinder's air spring the two agree to 0.1 % (the rod's mass, the
    PI, its valve: exact); with it, within 3 % on the position and 8 % on the pressure
    difference, what the sim's one-step model of the load leaves: it holds the carriage's
    velocity of the period's start in dF_L/dt = g c + K_L v (epneu_rt/sim/load.py), half a
    period of lag on the spring's force that the continuous model does not have."""
    e_y, e_dp = _plant_error("plant.load_actuator.stiffness=0")
    assert e_y <= 1e-3 and e_dp <= 1e-3
    e_y, e_dp = _plant_error()
    assert e_y <= 0.03 and e_dp <= 0.08


def test_the_load_cylinder_is_a_spring_above_its_pi_and_none_at_rest():
    """The vendor PI takes the load cylinder's air spring away at low frequency (F_L follows its
    reference whatever y does) and leaves it above the PI's crossover: F_L / y from the loaded
    continuous plant's load states alone."""
    lc = ll.LoadCylinder()
    wv = 2 * np.pi * lc.valve_hz
    # F_L/y = K_L s / (s + g kp wv/(s + wv) + g ki wv/(s (s + wv))) (dF = g c + K_L s y)
    def FL_over_y(f):
        s = 2j * np.pi * f
        c_over_F = -(lc.kp + lc.ki / s) * wv / (s + wv)
        return lc.stiffness * s / (s - lc.gain * c_over_F)
    assert abs(FL_over_y(0.01)) < 0.01 * lc.stiffness
    assert abs(FL_over_y(40.0)) == __import__("pytest").approx(lc.stiffness, rel=0.15)


# --- round 6c: the notch at the carriage's mode -------------------------------------------------
def test_the_notchs_centre_is_the_carriages_mode_on_both_air_springs():
    cfg = _cfg()
    f0, _c = ll.notch_from_rule(cfg, 1.2, 0.35)
    b = la.bench_from_config(cfg)
    k_air = la.air_spring_stiffness(b, la.operating_point(b, 0.0, 0.0))
    assert f0 == pytest.approx(np.sqrt((k_air + 71500.0) / 4.0) / (2 * np.pi), rel=1e-9)
    assert f0 == pytest.approx(30.1, abs=0.05)


def test_without_the_notch_the_family_loses_the_loop_and_with_it_every_bench_keeps_a_modulus_margin():
    """The configured cascade over the load cylinder's stiffness x 0.7 / 1 / 1.3, the spool at 45 /
    60 / 90 Hz and without the load cylinder: without the notch |S| peaks at 20 on the nominal
    bench (the 39.8 Hz mode, zeta 0.010) and a stiffer load cylinder is unstable; the design
    rule's notch (30.1 Hz, width 1.2, depth 0.35) keeps every one stable with |S| <= 2.5
    (a modulus margin of 0.4: GM >= 4.4 dB, PM >= 23 deg), its mode damped 7 times more."""
    cfg = _cfg()
    rows0 = ll.family(cfg, None)
    assert rows0[4].s_peak > 15.0 and rows0[4].mode_zeta < 0.02
    assert not all(r.stable for r in rows0[:9])
    _f0, c = ll.notch_from_rule(cfg, 1.2, 0.35)
    rows = ll.family(cfg, c)
    assert all(r.stable for r in rows)
    assert max(r.s_peak for r in rows) <= 2.5
    assert rows[4].mode_zeta > 7 * rows0[4].mode_zeta


def test_the_notch_cuts_the_commands_answer_to_a_carriage_force_at_the_line():
    """|u / F_c| at 36.2 Hz (the measured line), the closed loop with the load cylinder: the
    notch takes it to less than half (predicted 181 -> 73 mV/N); at 2 Hz it changes < 10 %."""
    cfg = _cfg()
    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    g = ll.cascade_gains_from_config(cfg, op)
    P3 = ll.plant_discrete_loaded(b, op, ll.load_bench(cfg), carriage_force=True)
    _f0, c = ll.notch_from_rule(cfg, 1.2, 0.35)
    off = ll.command_per_force(P3, ll.cascade_controller(g), [2.0, 36.2])
    on = ll.command_per_force(P3, ll.cascade_controller(g, c), [2.0, 36.2])
    assert on[1] < 0.5 * off[1]
    assert on[0] == pytest.approx(off[0], rel=0.1)


def test_the_carriage_force_input_is_the_load_path_without_the_load_cylinder():
    """plant_discrete_loaded(carriage_force=True) with no load cylinder: its third input is the
    exact F_ext's (the second), both a force on the carriage towards -y."""
    cfg = _cfg()
    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    P3 = ll.plant_discrete_loaded(b, op, None, carriage_force=True)
    assert np.allclose(P3.B[:, 1], P3.B[:, 2]) and np.abs(P3.B[:, 2]).max() > 0


def test_the_2_hz_load_uses_most_of_the_2_mm_in_the_linear_loop():
    """Issue 24's 200 N at 2 Hz row (measured 2.756 mm on the main job, the sawtooth on top):
    the linear loaded loop alone answers the load's reference with 9.57 um/N at 2 Hz (1.91 mm
    for 200 N; 9.19 without the notch), and a slow load (0.08 Hz, the paper's 500 sin 0.5t) with
    almost nothing: the vendor PI and the cascade's force estimate take it."""
    cfg = _cfg()
    at2 = ll.position_per_load_reference(cfg, 2.0)
    assert at2 == pytest.approx(9.569e-6, rel=0.01)
    assert ll.position_per_load_reference(_cfg("controller.cascade.notch_hz=0"), 2.0) == pytest.approx(9.194e-6, rel=0.01)
    assert 1.5e-3 < 200.0 * at2 < 2.756e-3
    assert ll.position_per_load_reference(cfg, 0.5 / (2 * math.pi)) < 0.05 * at2

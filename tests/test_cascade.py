"""The force cascade (controller.kind force_cascade, issue 24 item 2): its design math alone,
its configuration keys, and the 8 cases on the bench twin through `epneu-run --fast`
(configs/twin.yaml + twin-tuned.yaml with configs/twin-cascade.yaml; simulated time and seeded noise, so the
figures are the same on any machine)."""
import concurrent.futures
import json
import math
import os

import numpy as np
import pytest

from conftest import epneu_run
from epneu_rt import config
from epneu_rt.control.cascade import (ForceCascade, air_stiffness, cascade_gains, closed_loop_polynomial)
from epneu_rt.control.controller import build_controller
from epneu_rt.control.model import BenchModel, BenchParams
from epneu_rt.errors import DesignError

M, BV = 3.4, 50.0
K_AIR = 71695.0     # N/m: the air spring at the u = 0 equilibrium (5.016 bar), y = 0
# the twin with the exact F_ext and setting G: the main job before issue 27 item 3 (configs/sim.yaml
# is now the loaded twin with this cascade), the base the overlays below were measured on
UNLOADED = ("configs/twin.yaml", "configs/twin-tuned.yaml")


# --- design math, alone ------------------------------------------------------------------------
@pytest.mark.parametrize("f_force, f_pos, zeta, K", [(15.0, 7.0, 0.3, K_AIR), (10.0, 3.0, 0.5, K_AIR),
                                                     (20.0, 5.0, 0.7, 0.0)])
def test_the_gains_place_the_poles_asked_for(f_force, f_pos, zeta, K):
    """The linearised loop with cascade_gains' gains has exactly the poles the design names: a
    real one at -2 pi position_pole_hz and a pair of damping mode_damping, the three summing to
    k_f + b_v/M (the polynomial is built independently of the placement)."""
    k_f, k_p, k_d, k_i = cascade_gains(f_force, f_pos, zeta, M, BV, K, 0.0)
    assert k_f == pytest.approx(2 * math.pi * f_force) and k_i == 0.0
    roots = np.roots(closed_loop_polynomial(k_f, k_p, k_d, M, BV, K))
    real = roots[np.abs(roots.imag) < 1e-9].real
    pair = roots[roots.imag > 1e-9]
    w1 = 2 * math.pi * f_pos
    assert len(real) == 1 and real[0] == pytest.approx(-w1, rel=1e-9)
    assert len(pair) == 1
    assert -pair[0].real / abs(pair[0]) == pytest.approx(zeta, rel=1e-9)
    assert roots.real.sum() == pytest.approx(-(k_f + BV / M), rel=1e-12)


def test_keeping_the_air_spring_takes_velocity_gain_from_the_loop():
    """Same poles with and without the air spring: kept, the loop's own velocity gain k_d is
    lower by K/(M k_f) (the chambers supply that feedback without the link's delay)."""
    kept = cascade_gains(15.0, 7.0, 0.3, M, BV, K_AIR, 0.0)
    cancelled = cascade_gains(15.0, 7.0, 0.3, M, BV, 0.0, 0.0)
    assert kept[1] == pytest.approx(cancelled[1])
    assert cancelled[2] - kept[2] == pytest.approx(K_AIR / (M * kept[0]))


def test_the_integral_gain_is_a_pi_zero_at_force_integral_hz():
    k_f, _, _, k_i = cascade_gains(15.0, 7.0, 0.3, M, BV, K_AIR, force_integral_hz=2.0)
    assert k_i / k_f == pytest.approx(2 * math.pi * 2.0)


@pytest.mark.parametrize("args, key", [((0.0, 7.0, 0.3), "force_bandwidth_hz"), ((15.0, -1.0, 0.3), "position_pole_hz"),
                                       ((15.0, 7.0, 0.0), "mode_damping"), ((15.0, 20.0, 0.3), "position_pole_hz")])
def test_impossible_gains_name_the_key(args, key):
    with pytest.raises(DesignError, match=key):
        cascade_gains(*args, M, BV, K_AIR, 0.0)


def test_air_stiffness_is_k_s2_p_over_v():
    cfg = config.build()
    model = BenchModel(BenchParams.from_config(cfg["plant"]))
    p = model.equilibrium_pressure()
    assert air_stiffness(model, 0.0, p, p) == pytest.approx(1.2 * 0.0045 ** 2 * 2 * p / 3.4e-4, rel=1e-12)
    # off-centre: the smaller chamber is the stiffer
    assert air_stiffness(model, 0.03, p, p) > air_stiffness(model, 0.0, p, p)


# --- the configuration ---------------------------------------------------------------------------
def test_the_section_has_its_defaults_and_print_config_shows_it():
    c = config.build()["controller"]["cascade"]
    assert c == {"force_bandwidth_hz": 15.0, "position_pole_hz": 4.0, "mode_damping": 0.3,
                 "force_integral_hz": 0.0, "integral_limit": 200.0, "air_spring": "keep", "predict_s": 0.0, "pressure_ceiling": 690000.0,
                 "stick_velocity": 0.0, "flip_target": "estimate", "breakaway_pulse_s": 0.0, "breakaway_detect": 2.0e-6,
                 "breakaway_rate_limit": 0.0, "breakaway_rate_band": 20.0, "gap_force": "shift",
                 "load_force": "estimate", "load_force_filter_hz": 30.0,
                 "notch_hz": 0.0, "notch_width": 1.2, "notch_depth": 0.35,
                 "slip_brake": 0.0, "slip_brake_velocity": 0.02}
    r = epneu_run("--print-config")
    assert r.returncode == 0, r.stderr
    import yaml
    assert yaml.safe_load(r.stdout)["controller"]["cascade"] == c
    shown = r.stdout[r.stdout.index("cascade:"):]
    for key in c:
        assert f"{key}: " in shown, key


@pytest.mark.parametrize("setting, key", [("controller.cascade.mode_damping=-1", "controller.cascade.mode_damping"),
                                          ("controller.cascade.air_spring=maybe", "controller.cascade.air_spring"),
                                          ("controller.cascade.position_pole_hz=50", "position_pole_hz"),
                                          ("controller.cascade.flip_target=sideways", "controller.cascade.flip_target"),
                                          ("controller.cascade.breakaway_pulse_s=-0.001", "controller.cascade.breakaway_pulse_s"),
                                          ("controller.cascade.breakaway_pulse_s=0.5", "controller.cascade.breakaway_pulse_s"),
                                          ("controller.cascade.breakaway_detect=0", "controller.cascade.breakaway_detect"),
                                          ("controller.cascade.breakaway_rate_limit=-100", "controller.cascade.breakaway_rate_limit"),
                                          ("controller.cascade.breakaway_rate_limit=fast", "controller.cascade.breakaway_rate_limit"),
                                          ("controller.cascade.breakaway_rate_band=-1", "controller.cascade.breakaway_rate_band")])
def test_a_bad_cascade_key_exits_2_naming_it(setting, key):
    r = epneu_run("--config", "configs/twin.yaml", "--config", "configs/twin-tuned.yaml", "--config",
                  "configs/twin-cascade.yaml", "--fast",
                  "--no-record", "--quiet", "--set", "loop.duration=0.1", "--set", setting)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert any(key in ln for ln in lines), r.stderr


def test_compensation_values_with_the_cascade_are_refused_not_ignored():
    cfg = config.load([*UNLOADED, "configs/twin-cascade.yaml"],
                      ["controller.compensation.valve_offset=0.03"], typed=False)
    with pytest.raises(DesignError, match="compensation"):
        build_controller(cfg)


def test_the_cascade_arms_and_reports_its_gains():
    cfg = config.load([*UNLOADED, "configs/twin-cascade.yaml"], typed=False)
    ctl = build_controller(cfg)
    assert isinstance(ctl, ForceCascade) and ctl.kind == "force_cascade"
    from hal.base import Measurement

    p = 5.0157e5
    design = ctl.arm(0.0, Measurement(0.0, 0, 0.0, p, p))
    g = design["cascade"]
    assert g["air_stiffness"] == pytest.approx(K_AIR, rel=2e-3)
    assert (g["k_f"], g["k_p"], g["k_d"]) == pytest.approx(cascade_gains(15.0, 7.0, 0.3, M, BV, g["air_stiffness"], 0.0)[:3])


# --- the 8 cases on the twin, through epneu-run ----------------------------------------------------
REFS = {"sine": "{kind: sine, amplitude: 0.04, omega: 1.0}", "constant": "{kind: constant, value: 0.04}"}
EIGHT = [(r, tf) for r in REFS for tf in (2.0, 3.0, 4.0, 5.0)]


CASCADE = (*UNLOADED, "configs/twin-cascade.yaml")
# the twin with its load actuator (issue 27 item 3), the cascade calibrated on it: configs/sim.yaml
LOADED = (*UNLOADED, "configs/twin-load.yaml", "configs/twin-cascade.yaml", "configs/twin-load-cascade.yaml")


def _run(tmp, ref, tf, *sets, configs=CASCADE):
    path = os.path.join(tmp, f"{ref}-{tf:g}-{len(sets)}.json")
    extra = [a for s in sets for a in ("--set", s)]
    files = [a for c in configs for a in ("--config", c)]
    r = epneu_run(*files, "--fast", "--no-record",
                  "--quiet", "--summary", path, "--set", f"controller.tf={tf!r}", "--set", f"reference={REFS[ref]}",
                  *extra, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    with open(path) as fh:
        s = json.load(fh)
    return {"ref": ref, "tf": tf, "sigma_at_tf": s["tracking"]["sigma_at_tf"], "sup": s["tracking"]["max_abs_sigma_after_tf"],
            "faults": s["faults"], "max_abs_u": s["control"]["max_abs_u"], "tv_u": s["control"]["total_variation_u"]}


@pytest.fixture(scope="module")
def eight(tmp_path_factory):
    """The cascade's loops alone: no friction values, so no flip (nor friction rate)."""
    tmp = str(tmp_path_factory.mktemp("cascade"))
    off = ("controller.compensation.coulomb_friction=0.0", "controller.compensation.static_friction=0.0")
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda c: _run(tmp, *c, *off), EIGHT))


@pytest.fixture(scope="module")
def eight_flip(tmp_path_factory):
    """configs/twin-cascade.yaml as it is: the friction flip on, epneu-calibrate's values."""
    tmp = str(tmp_path_factory.mktemp("cascade-flip"))
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda c: _run(tmp, *c), EIGHT))


@pytest.mark.slow
def test_the_cascade_holds_the_8_cases_with_a_quiet_command(eight):
    """The loops alone (no friction values). Measured (docs/control.md, "The force cascade"): sup after tF 0.884-0.887 mm (sine),
    0.514-0.582 mm (constant); TV(u) 515-631 V (sine), 261-362 V (constant), against ismc G's
    3034-3105 and 1878-2111 V; max |u| <= 2.19 V; no fault with the supervisor on. It does NOT
    meet issue 24's 0.3 mm (nor issue 12's 0.5 mm in the sine cases): the bounds below are
    the measured figures with a small margin, so a regression shows."""
    assert len(eight) == 8
    for r in eight:
        assert r["faults"] == [], r
        assert r["max_abs_u"] <= 2.5, r
        bound = 0.95e-3 if r["ref"] == "sine" else 0.65e-3
        assert r["sup"] <= bound and abs(r["sigma_at_tf"]) <= bound, r
        assert r["tv_u"] <= (700.0 if r["ref"] == "sine" else 420.0), r
    print("\nforce_cascade: ref tF |sigma(tF)| mm, sup after tF mm, max|u| V, TV(u) V")
    for r in eight:
        print(f"  {r['ref']:8s} {r['tf']:g}  {abs(r['sigma_at_tf']) * 1e3:.3f}  {r['sup'] * 1e3:.3f}  "
              f"{r['max_abs_u']:.2f}  {r['tv_u']:.0f}")


@pytest.mark.slow     # 16 runs through epneu-run, ~13 s: CI's slow run; the flip alone is tested above
def test_the_friction_flip_takes_the_sine_cases_error_down_by_a_third(eight, eight_flip):
    """With the flip (configs/twin-cascade.yaml as it is). Measured (docs/control.md, "The
    friction flip"): sup after tF 0.528-0.537 mm (sine; 0.884-0.887 without), the constant
    cases as without it (no reversal of y_ref'); max |u| 3.73-3.94 V (the flip is a force step);
    no fault. Still short of issue 24's 0.3 mm: the bounds are the measured figures with a
    small margin, so a regression shows."""
    assert len(eight_flip) == 8
    without = {(r["ref"], r["tf"]): r for r in eight}
    for r in eight_flip:
        assert r["faults"] == [], r
        assert r["max_abs_u"] <= 4.2, r
        if r["ref"] == "sine":
            assert r["sup"] <= 0.57e-3, r
            assert r["sup"] <= 0.65 * without[("sine", r["tf"])]["sup"], (r, without[("sine", r["tf"])])
            assert r["tv_u"] <= 720.0, r
        else:
            # no reversal of the reference's velocity: the flip never acts, bit for bit the loops alone
            assert r["sup"] == without[("constant", r["tf"])]["sup"], r
    print("\nforce_cascade with the friction flip: ref tF |sigma(tF)| mm, sup after tF mm, max|u| V, TV(u) V")
    for r in eight_flip:
        print(f"  {r['ref']:8s} {r['tf']:g}  {abs(r['sigma_at_tf']) * 1e3:.3f}  {r['sup'] * 1e3:.3f}  "
              f"{r['max_abs_u']:.2f}  {r['tv_u']:.0f}")


def _flip_controller(*sets):
    cfg = config.load([*UNLOADED, "configs/twin-cascade.yaml"], list(sets), typed=False)
    return build_controller(cfg)


def test_the_last_slide_flip_starts_from_the_load_the_slide_saw_and_steps_by_the_breakaway():
    """flip_target last_slide: while sliding (|v_hat| > SLIDE_FACTOR stick_velocity) the load
    is F_hat minus the calibrated friction at v_hat; at a reversal while stuck, P_d leaves the
    law's value by that load - F_hat - F_s (F_s alone: from the load, the seals must be broken
    loose, not turned round from a sliding F_c), whatever F_hat held while stuck."""
    from epneu_rt.control.cascade import SLIDE_FACTOR
    from epneu_rt.control.model import friction_force

    ctl = _flip_controller("controller.cascade.flip_target=last_slide")
    F_c, F_s = 59.53, 89.67
    v_slide = 1.5 * SLIDE_FACTOR * ctl.stick_velocity
    F_f = friction_force(v_slide, F_c, F_s, ctl.f_stribeck, ctl.f_smoothing)[0]
    assert 59.0 < F_f < 90.0
    assert ctl._friction_flip(100.0, 300.0, v_slide, 1e-3) == 100.0      # sliding: the law's P_d
    assert ctl.F_load_slide == pytest.approx(300.0 - F_f)
    # slowing down below SLIDE_FACTOR stick_velocity: the load seen is kept
    assert ctl._friction_flip(100.0, 280.0, 0.5 * SLIDE_FACTOR * ctl.stick_velocity, 1e-3) == 100.0
    assert ctl.F_load_slide == pytest.approx(300.0 - F_f)
    # stuck, F_hat has followed P to 260 N; the reversal: from the slide's load, by -F_s
    assert ctl._friction_flip(100.0, 260.0, 0.0, 1e-3) == 100.0
    got = ctl._friction_flip(100.0, 260.0, 0.0, -1e-4)
    assert got == pytest.approx(100.0 - 260.0 + (300.0 - F_f) - F_s)
    assert ctl.stuck
    # the default (estimate) from the same history: F_hat held, -(F_c + F_s)
    ref = _flip_controller()
    for args in ((100.0, 300.0, v_slide, 1e-3), (100.0, 280.0, 0.003, 1e-3), (100.0, 260.0, 0.0, 1e-3)):
        ref._friction_flip(*args)
    assert ref._friction_flip(100.0, 260.0, 0.0, -1e-4) == pytest.approx(100.0 - (F_c + F_s))


def test_the_flip_steps_the_desired_force_by_the_calibrated_friction_at_a_reversal_while_stuck():
    """_friction_flip alone: stuck (|v_hat| below stick_velocity) when the desired velocity
    goes from + to -, P_d leaves the law's value by F_held - F_hat - (F_c + F_s), with F_hat held
    at its value at the reversal, until the piston slides; then the law's P_d again."""
    ctl = _flip_controller()
    F_c, F_s = 59.53, 89.67
    assert (ctl.f_coulomb, ctl.f_static, ctl.stick_velocity) == (F_c, F_s, 0.002)
    assert ctl._friction_flip(100.0, 300.0, 0.0, 1e-3) == 100.0      # before the reversal: the law's
    assert not ctl.stuck
    assert ctl._friction_flip(100.0, 300.0, 0.0, -1e-4) == pytest.approx(100.0 - (F_c + F_s))
    assert ctl.stuck and ctl.F_held == 300.0
    # still stuck, F_hat following P: the step is kept against the held estimate
    assert ctl._friction_flip(90.0, 250.0, 0.001, -2e-4) == pytest.approx(90.0 - 250.0 + 300.0 - (F_c + F_s))
    # it slides: the law's own P_d (F_hat now holds the new direction's friction)
    assert ctl._friction_flip(80.0, 200.0, -0.01, -3e-4) == 80.0
    assert not ctl.stuck
    # - to + the other way round
    ctl._friction_flip(0.0, 0.0, 0.0, -1e-3)
    assert ctl._friction_flip(0.0, 0.0, 0.0, 1e-3) == pytest.approx(F_c + F_s)


def test_the_flip_waits_for_a_real_reversal_while_stuck_and_gives_up_after_its_hold():
    ctl = _flip_controller()
    # moving when the desired velocity turns: no flip (the law's F_hat holds the friction)
    ctl._friction_flip(0.0, 0.0, 0.01, 1e-3)
    assert ctl._friction_flip(0.0, 0.0, 0.01, -1e-3) == 0.0 and not ctl.stuck
    # the desired velocity comes to 0 (after tF, a constant reference): no reversal, no flip
    ctl._reset_cascade()
    ctl._friction_flip(0.0, 0.0, 0.0, 1e-3)
    assert ctl._friction_flip(0.0, 0.0, 0.0, 0.0) == 0.0 and not ctl.stuck
    # a flip that never breaks the piston loose ends after STICK_HOLD_S
    from epneu_rt.control.cascade import STICK_HOLD_S

    ctl._reset_cascade()
    ctl._friction_flip(0.0, 0.0, 0.0, 1e-3)
    outs = [ctl._friction_flip(0.0, 0.0, 0.0, -1e-3) for _ in range(int(round(STICK_HOLD_S / ctl.period)) + 3)]
    n_held = sum(o != 0.0 for o in outs)
    assert n_held == int(round(STICK_HOLD_S / ctl.period)) + 1 and outs[-1] == 0.0


def test_without_friction_values_there_is_no_flip():
    """The flip feeds controller.compensation's calibrated friction forward: with none (a bench
    not calibrated; the arming prediction's frictionless model, epneu_rt/arming.py) the loops
    run alone."""
    ctl = _flip_controller("controller.compensation.coulomb_friction=0.0",
                           "controller.compensation.static_friction=0.0")
    assert ctl.stick_velocity == 0.0
    assert _flip_controller().stick_velocity == 0.002


def test_the_friction_feed_forward_is_a_rate_whose_sum_is_the_change_of_friction():
    """controller.compensation's Coulomb and breakaway (epneu-calibrate's values) enter as a
    force rate along the desired velocity: over a reversal of v_d its sum is F_f(after) -
    F_f(before), not a force added every cycle."""
    from epneu_rt.control.model import friction_force

    cfg = config.load([*UNLOADED, "configs/twin-cascade.yaml"],
                      ["controller.compensation={coulomb_friction: 59.5, static_friction: 89.7, "
                       "stribeck_velocity: 0.01, friction_smoothing: 0.001, friction_velocity: nominal}"], typed=False)
    ctl = build_controller(cfg)
    dt = ctl.period
    v_d = np.linspace(0.02, -0.02, 401)
    total = sum(ctl._friction_rate(dt, False, v, 0.0, 0.0) * dt for v in v_d)
    want = (friction_force(v_d[-1], 59.5, 89.7, 0.01, 0.001)[0] - friction_force(v_d[0], 59.5, 89.7, 0.01, 0.001)[0])
    assert total == pytest.approx(want, rel=1e-9)
    assert want == pytest.approx(-2 * (59.5 + (89.7 - 59.5) * math.exp(-4)), rel=1e-9)
    assert ctl._friction_rate(dt, True, 0.0, 0.0, 0.0) == 0.0      # a gap: no rate from a stale value


@pytest.fixture(scope="module")
def eight_loaded(tmp_path_factory):
    """The twin with its load actuator (plant.load_actuator pid_cylinder, the load commanded by
    the daemon) and the cascade told what a user of that bench has: epneu-calibrate's friction
    on it, the rod's mass, flip_target last_slide (configs/twin-load-cascade.yaml)."""
    tmp = str(tmp_path_factory.mktemp("cascade-loaded"))
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda c: _run(tmp, *c, configs=LOADED), EIGHT))


@pytest.mark.slow     # 8 runs through epneu-run
def test_with_the_load_actuator_the_cascade_holds_the_8_cases_within_half_a_millimetre(eight_loaded):
    """Issue 27 item 3's condition (docs/control.md, "With the load actuator"): measured sup
    after tF 0.431-0.480 mm (sine), 0.369-0.417 mm (constant), TV(u) 1586-1862 / 443-545 V,
    max |u| <= 6.6 V, no fault; setting G on the same load model misses 0.5 mm in 3 of 8 (worst
    0.589 mm). 0.5 mm is the issue's bound itself; TV(u) is bounded for regressions."""
    assert len(eight_loaded) == 8
    for r in eight_loaded:
        assert r["faults"] == [], r
        assert r["sup"] <= 0.5e-3 and abs(r["sigma_at_tf"]) <= 0.5e-3, r
        assert r["max_abs_u"] <= 7.5, r
        assert r["tv_u"] <= (2000.0 if r["ref"] == "sine" else 600.0), r
    print("\nforce_cascade with the load actuator: ref tF |sigma(tF)| mm, sup after tF mm, max|u| V, TV(u) V")
    for r in eight_loaded:
        print(f"  {r['ref']:8s} {r['tf']:g}  {abs(r['sigma_at_tf']) * 1e3:.3f}  {r['sup'] * 1e3:.3f}  "
              f"{r['max_abs_u']:.2f}  {r['tv_u']:.0f}")


# --- the breakaway pulse (controller.cascade.breakaway_pulse_s; docs/control.md, "Round 4") ------
PULSE = ("controller.cascade.breakaway_pulse_s=0.003",)


def test_the_breakaway_pulse_takes_the_calibrated_drop_out_at_the_valve_when_the_position_moves():
    """_breakaway alone: after REST_CYCLES cycles with the measured position still, a move of
    breakaway_detect fires a pulse: for breakaway_pulse_s / T cycles a force rate of
    -(F_s - F_c) / breakaway_pulse_s (N/s, the direction against the move), the same drop held in
    P_d (drop_offset), then handed back to F_hat over BREAKAWAY_DECAY_S; back at rest the offset
    is gone and the detector re-arms."""
    from epneu_rt.control.cascade import BREAKAWAY_DECAY_S, REST_CYCLES

    ctl = _flip_controller(*PULSE)
    drop = 89.67 - 59.53
    T = ctl.period
    assert ctl.pulse_cycles == 3 and ctl.stribeck_drop == pytest.approx(drop)
    y0, det = 0.010, ctl.breakaway_detect
    assert det == 2e-6
    slow = 0.5 * ctl.f_stribeck
    # at rest, not yet armed: nothing (the first sample is a move from the reset's 0: REST_CYCLES after it)
    for k in range(REST_CYCLES + 1):
        assert ctl._breakaway(y0, slow, 0.0, 0.0) == 0.0
        assert ctl.breakaway_armed == (k == REST_CYCLES)
    assert ctl.breakaway_armed and ctl.drop_offset == 0.0
    # a move smaller than breakaway_detect: still at rest
    assert ctl._breakaway(y0 + 0.5 * det, slow, 0.0, 0.0) == 0.0
    # it breaks loose upwards: three cycles of -drop/3 per cycle
    rates = [ctl._breakaway(y0 + det * (1 + k), slow, 0.0, 0.0) for k in range(3)]
    assert rates == pytest.approx([-drop / 3 / T] * 3)
    assert ctl.drop_offset == pytest.approx(-drop) and ctl.breakaways == 1 and not ctl.breakaway_armed
    # sliding on: no second pulse; the offset decays at BREAKAWAY_DECAY_S
    assert ctl._breakaway(y0 + 10 * det, slow, 0.0, 0.0) == 0.0
    assert ctl.drop_offset == pytest.approx(-drop * math.exp(-T / BREAKAWAY_DECAY_S))
    # stuck again: after REST_CYCLES the offset goes and the detector re-arms; a move down fires +drop
    for _ in range(REST_CYCLES):
        ctl._breakaway(y0 + 10 * det, slow, 0.0, 0.0)
    assert ctl.breakaway_armed and ctl.drop_offset == 0.0
    assert ctl._breakaway(y0 + 8 * det, -slow, 0.0, 0.0) == pytest.approx(drop / 3 / T)
    assert ctl.breakaways == 2


def test_the_breakaway_pulse_waits_for_a_slow_desired_motion_and_needs_friction_values():
    """No pulse while the desired velocity is past the calibrated Stribeck velocity
    (controller.compensation.stribeck_velocity: there the piston slides on, the drop is F_hat's);
    off by default, and off without friction values (no drop known)."""
    from epneu_rt.control.cascade import REST_CYCLES

    ctl = _flip_controller(*PULSE)
    for _ in range(REST_CYCLES + 1):
        ctl._breakaway(0.0, 0.0, 0.0, 0.0)
    assert ctl.breakaway_armed
    assert ctl._breakaway(1e-5, 2.0 * ctl.f_stribeck, 0.0, 0.0) == 0.0 and ctl.breakaways == 0
    assert _flip_controller().pulse_cycles == 0
    assert _flip_controller(*PULSE, "controller.compensation.coulomb_friction=0.0",
                            "controller.compensation.static_friction=0.0").pulse_cycles == 0


@pytest.fixture(scope="module")
def eight_pulse(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("cascade-pulse"))
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda c: _run(tmp, *c, *PULSE), EIGHT))


@pytest.mark.slow     # 8 runs through epneu-run
def test_the_breakaway_pulse_takes_the_constant_cases_within_0_3_mm(eight_pulse):
    """configs/twin-cascade.yaml with breakaway_pulse_s 0.003. Measured (docs/control.md, "Round
    4"): the constant cases 0.194-0.219 mm after tF (0.514-0.582 without the pulse): issue 24's
    0.3 mm met there; the sine cases 0.486-0.596 mm (0.528-0.537 without): NOT met, sine tF = 4
    worse than without. max |u| <= 3.72 V, no fault. The bounds are the measured figures with a
    small margin, so a regression shows."""
    assert len(eight_pulse) == 8
    for r in eight_pulse:
        assert r["faults"] == [], r
        assert r["max_abs_u"] <= 4.0, r
        if r["ref"] == "constant":
            assert r["sup"] <= 0.23e-3, r
            assert r["tv_u"] <= 1050.0, r
        else:
            assert r["sup"] <= 0.61e-3, r
            assert r["tv_u"] <= 720.0, r
    print("\nforce_cascade with the breakaway pulse: ref tF |sigma(tF)| mm, sup after tF mm, max|u| V, TV(u) V")
    for r in eight_pulse:
        print(f"  {r['ref']:8s} {r['tf']:g}  {abs(r['sigma_at_tf']) * 1e3:.3f}  {r['sup'] * 1e3:.3f}  "
              f"{r['max_abs_u']:.2f}  {r['tv_u']:.0f}")


@pytest.fixture(scope="module")
def eight_pulse_last_slide(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("cascade-pulse-ls"))
    sets = (*PULSE, "controller.cascade.flip_target=last_slide")
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda c: _run(tmp, *c, *sets), EIGHT))


@pytest.mark.slow     # 8 runs through epneu-run
def test_the_breakaway_pulse_with_the_last_slide_flip_holds_the_8_cases_within_half_a_millimetre(eight_pulse_last_slide):
    """breakaway_pulse_s 0.003 and flip_target last_slide (the flip aims at the breakaway level
    the last slide implies, so its step arrives there slowly: the bound's low-rate regime).
    Measured (docs/control.md, "Round 4"): sine 0.465-0.488 mm, constant 0.194-0.219 mm after
    tF, worst 0.488 (G 0.492, the flip alone 0.582); max |u| <= 5.17 V, no fault. Issue 24's
    0.3 mm is NOT met in the sine cases; the bounds are the measured figures with a small margin."""
    assert len(eight_pulse_last_slide) == 8
    for r in eight_pulse_last_slide:
        assert r["faults"] == [], r
        assert r["max_abs_u"] <= 5.5, r
        assert r["sup"] <= (0.5e-3 if r["ref"] == "sine" else 0.23e-3), r
    print("\nforce_cascade, breakaway pulse + last_slide: ref tF |sigma(tF)| mm, sup after tF mm, max|u| V, TV(u) V")
    for r in eight_pulse_last_slide:
        print(f"  {r['ref']:8s} {r['tf']:g}  {abs(r['sigma_at_tf']) * 1e3:.3f}  {r['sup'] * 1e3:.3f}  "
              f"{r['max_abs_u']:.2f}  {r['tv_u']:.0f}")


# --- the rate-limited approach (controller.cascade.breakaway_rate_limit; docs/control.md, "Round 5") --
LIMIT = ("controller.cascade.breakaway_rate_limit=1000.0",)


def _armed(ctl, y0=0.010, P=-400.0, tr=5.0):
    """The detector armed at y0: REST_CYCLES + 1 samples at rest."""
    from epneu_rt.control.cascade import REST_CYCLES

    for _ in range(REST_CYCLES + 1):
        ctl._breakaway(y0, 0.0, P, tr)
    assert ctl.breakaway_armed


def test_each_breakaway_records_its_level_per_direction_relative_to_the_last_slides_load():
    """With the rate limit on and no pulse, the detector still runs: a move of
    breakaway_detect from rest records P_hat then, less the load the last slide saw, as the
    level of that direction (and its time); no pulse fires. Off by default: no level kept."""
    ctl = _flip_controller(*LIMIT)
    assert ctl.pulse_cycles == 0 and ctl.breakaway_rate_limit == 1000.0 and ctl.breakaway_rate_band == 20.0
    assert ctl.level_up != ctl.level_up and ctl.level_down != ctl.level_down    # NaN: none seen yet
    ctl.F_load_slide = 120.0
    _armed(ctl)
    det = ctl.breakaway_detect
    assert ctl._breakaway(0.010 + 1.5 * det, 0.0, 310.0, 5.1) == 0.0    # upwards at P_hat 310 N
    assert ctl.level_up == pytest.approx(190.0) and ctl.t_level_up == 5.1 and ctl.breakaways == 0
    assert ctl.level_down != ctl.level_down
    ctl.F_load_slide = 100.0
    _armed(ctl, y0=0.011)
    ctl._breakaway(0.011 - 1.5 * det, 0.0, -60.0, 5.3)                  # downwards at -60 N
    assert ctl.level_down == pytest.approx(-160.0) and ctl.t_level_down == 5.3
    assert ctl.level_up == pytest.approx(190.0)
    assert _flip_controller().breakaway_rate_limit == 0.0


def test_the_approach_is_fast_to_the_band_then_at_the_limit_until_the_piston_goes():
    """While the piston rests behind the desired motion and a fresh level (LEVEL_AGE_S) is
    known in that direction: more than the band short of level + the last slide's load, P_d
    is raised to band short of it (the force loop's k_f times the difference added to the
    rate); within the band or past it, the rate is the limit in that direction; sliding, no
    level, or ahead of the desired motion: the rate as asked."""
    from epneu_rt.control.cascade import LEVEL_AGE_S

    ctl = _flip_controller(*LIMIT)
    ctl.arm(0.0, _rest_measurement())
    ctl.F_load_slide = 100.0
    ctl.level_up, ctl.t_level_up = 200.0, 5.0          # predicted upward breakaway at 300 N
    ctl.level_down, ctl.t_level_down = -200.0, 5.0     # downward at -100 N
    _armed(ctl)
    k_f = ctl.k_f
    # behind (e < 0) while the desired motion goes up, 60 N short: P_d raised to 280 N
    rate = ctl._approach(50.0, 240.0, 250.0, -1e-4, 0.005, 5.05)
    assert rate == pytest.approx(50.0 + k_f * 30.0) and ctl.P_d == 280.0 and not ctl.rate_capped
    # the law's P_d already past the floor: the rate as asked
    assert ctl._approach(50.0, 240.0, 290.0, -1e-4, 0.005, 5.05) == 50.0
    # within the band, and past the level: the limit, whatever the loops ask
    for P_pred, asked in ((285.0, 4000.0), (285.0, -300.0), (310.0, 20.0)):
        assert ctl._approach(asked, P_pred, 250.0, -1e-4, 0.005, 5.05) == 1000.0 and ctl.rate_capped
    # downwards, within the band of -100 N
    assert ctl._approach(-50.0, -90.0, -95.0, 1e-4, -0.005, 5.05) == -1000.0
    # ahead of the desired motion, or the level stale: only the cap within the band
    assert ctl._approach(300.0, 285.0, 250.0, +1e-4, 0.005, 5.05) == 300.0
    assert ctl._approach(4000.0, 285.0, 250.0, +1e-4, 0.005, 5.05) == 1000.0
    assert ctl._approach(4000.0, 250.0, 250.0, +1e-4, 0.005, 5.05) == 4000.0     # far from it
    assert ctl._approach(300.0, 240.0, 250.0, -1e-4, 0.005, 5.0 + LEVEL_AGE_S + 0.01) == 300.0
    # sliding (the detector not armed): nothing
    ctl._breakaway(0.0105, 0.0, 0.0, 5.1)
    assert not ctl.breakaway_armed
    assert ctl._approach(4000.0, 285.0, 250.0, -1e-4, 0.005, 5.1) == 4000.0 and not ctl.rate_capped


def _rest_measurement():
    from hal.base import Measurement
    p = 5.0157e5
    return Measurement(0.0, 0, 0.0, p, p)


@pytest.mark.slow     # 2 runs through epneu-run
def test_the_rate_limit_on_the_main_job_takes_sine_tf2_down_but_not_the_8_cases(tmp_path):
    """configs/sim.yaml (the loaded twin) with breakaway_rate_limit 500 N/s. Measured
    (docs/control.md, "Round 5"): sine tF = 2 0.480 -> 0.437 mm, sine tF = 3 0.474 -> 0.565 mm
    (the 8 cases' worst; without the limit 0.480): it does NOT beat the main job's setting.
    The bounds are the measured figures with a small margin, so a regression shows."""
    # on the main job as round 5 measured it, without the notch (round 6c) it took later
    out = [_run(str(tmp_path), "sine", tf, "controller.cascade.breakaway_rate_limit=500.0", "controller.cascade.notch_hz=0",
                configs=("configs/sim.yaml",))
           for tf in (2.0, 3.0)]
    for r in out:
        assert r["faults"] == [], r
    assert out[0]["sup"] <= 0.45e-3, out[0]
    assert out[1]["sup"] <= 0.58e-3, out[1]

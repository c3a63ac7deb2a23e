"""The force cascade's slip brake (controller.cascade.slip_brake, issue 24 round 6d;
docs/control.md, "Round 6d: a brake on the slide"): its numbers alone, that it acts only in a
slide of the main job's real run, its bound, off = bit for bit, its keys, the measured figures
through `epneu-run --fast`, and the compiled build against the pure one."""
import json
import math
import os

import numpy as np
import pytest

from conftest import epneu_run
from epneu_rt import _build, config
from epneu_rt.control.cascade import BRAKE_FADE_S, BRAKE_LIMIT_V, GUARD_LOOKAHEAD, SLOW_FACTOR
from epneu_rt.control.controller import build_controller
from epneu_rt.simulate import simulate

MAIN = "configs/sim.yaml"
K_B = 100000.0          # N/m: the analysis' choice (research/cascade_brake.py)
NO_NOTCH = "controller.cascade.notch_hz=0"     # the main job as round 6d measured it, before round 6c
B_VALVE = 3140.0        # N/(s V): the valve's force gain at 5.0157 bar, flow scale 0.1 (docs/control.md rule 1)


def _controller(*sets):
    cfg = config.load([MAIN], [f"controller.cascade.slip_brake={K_B}", *sets], typed=False)
    ctl = build_controller(cfg)
    from hal.base import Measurement
    p = 5.0157e5
    ctl.arm(0.0, Measurement(0.0, 0, 0.0, p, p))
    return ctl


# --- its numbers, alone --------------------------------------------------------------------------
def test_the_brake_acts_only_on_a_slip_past_the_desired_position_against_a_slow_desired_motion():
    """-K_b (v_hat - v_d) in the force rate while |v_hat - v_d| > slip_brake_velocity, |v_d| <
    SLOW_FACTOR of it, and the piston past y_d by the time the brake acts (e + slip x
    GUARD_LOOKAHEAD of the slip's sign); its integral held in P_d (brake_offset)."""
    ctl = _controller()
    thr = ctl.slip_brake_velocity
    assert ctl.slip_brake == K_B and thr == 0.02
    T = ctl.period
    # a slip upwards past y_d (e > 0), the desired motion slow: the brake
    ctl._slip_brake(1e-4, 0.05, 0.002)
    assert ctl.braking and ctl.brake_rate == pytest.approx(-K_B * 0.048)
    assert ctl.brake_offset == pytest.approx(-K_B * 0.048 * T)
    # downwards, and behind y_d now but past it when the brake acts (e + slip T_lag < 0)
    e = 0.9 * 0.04 * GUARD_LOOKAHEAD
    ctl._slip_brake(e, -0.04, 0.0)
    assert ctl.braking and ctl.brake_rate == pytest.approx(K_B * 0.04)
    # a slip that catches up with y_d (it will not be past it when the brake acts): nothing
    off0 = ctl.brake_offset
    ctl._slip_brake(1e-3, -0.05, 0.0)
    assert not ctl.braking and ctl.brake_rate == 0.0
    assert ctl.brake_offset == pytest.approx(off0 * math.exp(-T / BRAKE_FADE_S))    # fading
    # below the threshold, or the desired motion not slow: nothing
    for e, v, v_d in ((1e-4, 0.9 * thr, 0.0), (1e-4, -0.9 * thr, 0.0),
                      (1e-4, 0.08, 1.01 * SLOW_FACTOR * thr), (-1e-4, -0.08, -1.01 * SLOW_FACTOR * thr)):
        ctl._slip_brake(e, v, v_d)
        assert not ctl.braking and ctl.brake_rate == 0.0, (e, v, v_d)


def test_the_brake_is_bounded_at_brake_limit_v_through_the_valves_gain():
    """|u_b| <= BRAKE_LIMIT_V: the rate at most BRAKE_LIMIT_V x B, B = M phi at the measured
    pressures at arming (3140 N/(s V) at 5.0157 bar on the main job's valve)."""
    ctl = _controller()
    assert ctl.brake_rate_max == pytest.approx(BRAKE_LIMIT_V * B_VALVE, rel=0.01)
    ctl._slip_brake(1e-4, 0.5, 0.0)          # 0.5 m/s: -50 kN/s asked
    assert ctl.brake_rate == -ctl.brake_rate_max
    ctl._slip_brake(-1e-4, -0.5, 0.0)
    assert ctl.brake_rate == ctl.brake_rate_max


def test_off_by_default_and_off_keeps_no_state():
    cfg = config.load([MAIN], [], typed=False)
    assert cfg["controller"]["cascade"]["slip_brake"] == 0.0
    ctl = build_controller(cfg)
    assert ctl.slip_brake == 0.0 and ctl.brake_offset == 0.0 and ctl.brake_rate == 0.0


# --- in the main job's run -------------------------------------------------------------------------
def _brake_in_a_run(duration=6.0):
    """The main job (sine tF = 2) with the brake, in simulated time, every cycle's (t, v_hat,
    v_d, braking, brake_rate) and the controller: the step wrapped, so pure Python only."""
    cfg = config.load([MAIN], [f"controller.cascade.slip_brake={K_B}"], typed=False)
    ctl = build_controller(cfg)
    log = []
    orig = ctl.step

    def step(t, m):
        u = orig(t, m)
        log.append((t, ctl.v_hat, ctl.v_hat - ctl.sigma_dot + ctl.xs2, float(ctl.braking), ctl.brake_rate))
        return u

    ctl.step = step
    simulate(cfg, duration, controller=ctl)
    return np.array(log), ctl


def _check_brake_in_a_run():
    L, ctl = _brake_in_a_run()
    thr = ctl.slip_brake_velocity
    br = L[:, 3] > 0.5
    slip = L[:, 1] - L[:, 2]
    assert br.sum() > 10, br.sum()          # it does act
    assert np.all(np.abs(slip[br]) > thr) and np.all(np.abs(L[br, 2]) < SLOW_FACTOR * thr)
    assert np.all(L[~br, 4] == 0.0)
    assert np.all(np.abs(L[br, 4]) <= ctl.brake_rate_max)
    after = L[:, 0] >= 2.0
    assert br[after].mean() < 0.1, br[after].mean()
    print("ok", int(br.sum()))


def test_in_the_main_jobs_run_the_brake_acts_only_in_slides_and_within_its_bound():
    """configs/sim.yaml (the loaded twin, sine tF = 2, 6 s) with slip_brake 100 kN/m, in
    simulated time: every braking cycle has |v_hat - v_d| past the threshold and |v_d| below
    SLOW_FACTOR of it, |brake_rate| within its bound; the brake is off in the rest, and in most
    cycles after tF (it is not a continuous gain: research/cascade_brake.py). The loop's step is
    wrapped to read the brake every cycle: pure Python, in a process of its own if this one runs
    the compiled build."""
    if _build.pure_requested():
        _check_brake_in_a_run()
        return
    import subprocess
    import sys
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, EPNEU_PURE_PYTHON="1", PYTHONPATH=here + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", "import test_cascade_slip as t; t._check_brake_in_a_run()"],
                       capture_output=True, text=True, cwd=os.path.dirname(here), env=env, timeout=600)
    assert p.returncode == 0 and p.stdout.startswith("ok"), p.stderr[-3000:]


def _run(tmp, ref, tf, *sets):
    refs = {"sine": "{kind: sine, amplitude: 0.04, omega: 1.0}", "constant": "{kind: constant, value: 0.04}"}
    path = os.path.join(tmp, f"{ref}-{tf:g}-{len(sets)}.json")
    extra = [a for s in sets for a in ("--set", s)]
    r = epneu_run("--config", MAIN, "--fast", "--no-record", "--quiet", "--summary", path,
                  "--set", f"controller.tf={tf!r}", "--set", f"reference={refs[ref]}", *extra, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    with open(path) as fh:
        s = json.load(fh)
    return s


@pytest.mark.slow     # 3 runs through epneu-run
def test_off_is_the_main_job_bit_for_bit_whatever_its_threshold(tmp_path):
    """slip_brake 0 with another slip_brake_velocity is the main job as it is: the same
    tracking and command figures to the last bit (sine tF = 2: 0.480 mm, docs/control.md)."""
    plain = _run(str(tmp_path), "sine", 2.0, NO_NOTCH)
    off = _run(str(tmp_path), "sine", 2.0, NO_NOTCH, "controller.cascade.slip_brake=0.0",
               "controller.cascade.slip_brake_velocity=0.005")
    assert off["tracking"] == plain["tracking"] and off["control"] == plain["control"]
    assert round(plain["tracking"]["max_abs_sigma_after_tf"] * 1e3, 3) == 0.480
    on = _run(str(tmp_path), "sine", 2.0, NO_NOTCH, f"controller.cascade.slip_brake={K_B}")
    assert on["tracking"] != plain["tracking"]


@pytest.mark.slow     # 2 runs through epneu-run
def test_the_brake_on_the_main_job_does_not_beat_it(tmp_path):
    """The measured figures (docs/control.md, "Round 6d"; research/cascade_probe.py --only
    eight, the same to the digit): with slip_brake 100 kN/m the constant tF = 2 goes 0.417 ->
    0.261 mm, the sine tF = 2 0.480 -> 0.651 mm: the brake does NOT beat the main job. The
    bounds are the measured figures with a small margin, so a regression shows."""
    sine = _run(str(tmp_path), "sine", 2.0, NO_NOTCH, f"controller.cascade.slip_brake={K_B}")
    const = _run(str(tmp_path), "constant", 2.0, NO_NOTCH, f"controller.cascade.slip_brake={K_B}")
    for s in (sine, const):
        assert s["faults"] == [], s["faults"]
    assert const["tracking"]["max_abs_sigma_after_tf"] <= 0.27e-3
    assert 0.6e-3 <= sine["tracking"]["max_abs_sigma_after_tf"] <= 0.66e-3


# --- the keys --------------------------------------------------------------------------------------
def test_print_config_shows_the_keys():
    r = epneu_run("--config", MAIN, "--print-config")
    assert r.returncode == 0, r.stderr
    shown = r.stdout[r.stdout.index("cascade:"):]
    assert "slip_brake: 0.0" in shown and "slip_brake_velocity: 0.02" in shown


@pytest.mark.parametrize("setting, key", [("controller.cascade.slip_brake=-1", "controller.cascade.slip_brake"),
                                          ("controller.cascade.slip_brake=stiff", "controller.cascade.slip_brake"),
                                          ("controller.cascade.slip_brake_velocity=0", "controller.cascade.slip_brake_velocity"),
                                          ("controller.cascade.slip_brake_velocity=1", "controller.cascade.slip_brake_velocity")])
def test_a_bad_brake_key_exits_2_naming_it(setting, key):
    r = epneu_run("--config", MAIN, "--fast", "--no-record", "--quiet", "--set", "loop.duration=0.1",
                  "--set", setting)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert any(key in ln for ln in lines), r.stderr


# --- compiled == pure ------------------------------------------------------------------------------
@pytest.mark.slow     # a pure-Python run in a process of its own
@pytest.mark.skipif(_build.pure_requested(), reason="EPNEU_PURE_PYTHON set: nothing compiled to compare")
def test_the_compiled_brake_is_the_pure_one_bit_for_bit(tmp_path):
    """The main job with the brake on, 3 s through epneu-run: the compiled build's every cycle
    equals the pure-Python source's (tests/test_compiled.py's comparison)."""
    from test_compiled import TIMING_FIELDS, _run as run_both

    if not _build.compiled():
        pytest.fail(f"hot path not compiled ({_build.status()['reason']}): nothing to compare")
    sets = [f"controller.cascade.slip_brake={K_B}"]
    s_c, rows_c = run_both(tmp_path, "brake", False, sets, MAIN)
    s_p, rows_p = run_both(tmp_path, "brake", True, sets, MAIN)
    assert s_c["build"]["compiled"] and not s_p["build"]["compiled"]
    assert len(rows_c) == len(rows_p) == 3001
    for rc, rp in zip(rows_c, rows_p):
        for k in rc:
            if k not in TIMING_FIELDS:
                assert rc[k] == rp[k] or (rc[k] != rc[k] and rp[k] != rp[k]), (rc["t"], k, rc[k], rp[k])
    assert s_c["tracking"] == s_p["tracking"] and s_c["control"] == s_p["control"]

"""Round 6c: the notch on the force cascade's force error at the load cylinder's mode
(epneu_rt/control/shaping.py; controller.cascade.notch_hz / notch_width / notch_depth;
docs/control.md, "Round 6c: the load cylinder's mode")."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import epneu_run
from epneu_rt import config
from epneu_rt.control.shaping import NotchFilter, notch_coefficients, notch_response
from epneu_rt.errors import DesignError

T = 1e-3


# --- the design, alone ---------------------------------------------------------------------------
@pytest.mark.parametrize("f0, width, depth", [(30.1, 1.2, 0.35), (30.1, 0.8, 0.0), (120.0, 2.0, 0.5), (5.0, 0.3, 0.1)])
def test_the_notch_has_its_depth_at_the_centre_and_unity_at_0_and_nyquist(f0, width, depth):
    c = notch_coefficients(f0, width, depth, T)
    assert abs(notch_response(c, f0, T)) == pytest.approx(depth, abs=1e-12)
    assert notch_response(c, 0.0, T) == pytest.approx(1.0, abs=1e-12)
    assert notch_response(c, 0.5 / T, T) == pytest.approx(1.0, abs=1e-12)
    # the centre is the minimum of the gain, and the gain never exceeds 1
    f = np.linspace(0.1, 0.5 / T - 0.1, 4001)
    g = np.abs([notch_response(c, fi, T) for fi in f])
    assert g.max() <= 1.0 + 1e-12
    assert abs(f[int(np.argmin(g))] - f0) <= 0.2


def test_the_notch_is_unity_away_from_its_band_and_its_width_is_the_3db_band():
    """Width 1.2 at 30.1 Hz (the main job's design): within 0.5 % of 1 at 2 Hz and within 2 %
    at 200 Hz; with depth 0 the gain is 1/sqrt(2) at the analogue band edges
    f0 (sqrt(1 + w^2/4) -+ w/2) (within 3 %: the bilinear transform warps away from f0)."""
    c = notch_coefficients(30.1, 1.2, 0.35, T)
    assert abs(notch_response(c, 2.0, T)) == pytest.approx(1.0, abs=5e-3)
    assert abs(notch_response(c, 200.0, T)) == pytest.approx(1.0, abs=2e-2)
    f0, w = 30.1, 0.8
    c0 = notch_coefficients(f0, w, 0.0, T)
    for edge in (f0 * (math.sqrt(1 + w * w / 4) - w / 2), f0 * (math.sqrt(1 + w * w / 4) + w / 2)):
        assert abs(notch_response(c0, edge, T)) == pytest.approx(1 / math.sqrt(2), rel=0.03)


def test_the_filter_steps_its_design():
    """NotchFilter fed a sine at the centre and at 3 Hz: the steady-state amplitude is the design's
    gain there (least squares over the last second of 4 s)."""
    c = notch_coefficients(30.1, 1.2, 0.35, T)
    for f in (30.1, 3.0, 80.0):
        flt = NotchFilter(c)
        n = 4000
        t = np.arange(n) * T
        y = np.array([flt.step(math.sin(2 * math.pi * f * tk)) for tk in t])
        tail = slice(3000, n)
        X = np.column_stack([np.sin(2 * math.pi * f * t[tail]), np.cos(2 * math.pi * f * t[tail])])
        a, b = np.linalg.lstsq(X, y[tail], rcond=None)[0]
        H = notch_response(c, f, T)
        assert math.hypot(a, b) == pytest.approx(abs(H), rel=1e-6)
    flt.reset()
    assert (flt.s1, flt.s2) == (0.0, 0.0)
    assert flt.step(1.0) == pytest.approx(c[0], abs=0)


@pytest.mark.parametrize("args, key", [((0.0, 1.2, 0.35), "notch_hz"), ((500.0, 1.2, 0.35), "notch_hz"),
                                       ((30.0, 0.0, 0.35), "notch_width"), ((30.0, 1.2, 1.0), "notch_depth"),
                                       ((30.0, 1.2, -0.1), "notch_depth"), ((math.nan, 1.2, 0.35), "notch_hz")])
def test_the_design_refuses_bad_values_naming_the_key(args, key):
    with pytest.raises(DesignError, match=f"controller.cascade.{key}"):
        notch_coefficients(*args, T)


# --- the keys --------------------------------------------------------------------------------------
def test_the_notch_keys_default_off_and_print_config_shows_them():
    c = config.build()["controller"]["cascade"]
    assert (c["notch_hz"], c["notch_width"], c["notch_depth"]) == (0.0, 1.2, 0.35)
    r = epneu_run("--print-config")
    assert r.returncode == 0, r.stderr
    shown = r.stdout[r.stdout.index("cascade:"):]
    for line in ("notch_hz: 0.0", "notch_width: 1.2", "notch_depth: 0.35"):
        assert line in shown


@pytest.mark.parametrize("setting, key", [("controller.cascade.notch_hz=-1", "controller.cascade.notch_hz"),
                                          ("controller.cascade.notch_hz=500", "controller.cascade.notch_hz"),
                                          ("controller.cascade.notch_width=0", "controller.cascade.notch_width"),
                                          ("controller.cascade.notch_depth=1", "controller.cascade.notch_depth"),
                                          ("controller.cascade.notch_depth=deep", "controller.cascade.notch_depth")])
def test_a_bad_notch_key_exits_2_naming_it(setting, key):
    r = epneu_run("--config", "configs/sim.yaml", "--fast", "--no-record", "--quiet",
                  "--set", "loop.duration=0.1", "--set", setting)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert any(key in ln for ln in lines), r.stderr


# --- on the main job ---------------------------------------------------------------------------------
def _band_rms(x, dt, lo, hi):
    x = x - x.mean()
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(x.size, dt)
    X[(f < lo) | (f > hi)] = 0.0
    return float(np.sqrt(np.mean(np.fft.irfft(X, x.size) ** 2)))


def _main_job_u(tmp_path, name, *sets):
    from epneu_rt.record import read_cycles

    out = tmp_path / f"{name}.mcap"
    r = epneu_run("--config", "configs/sim.yaml", "--fast", "--quiet", "--set", "loop.duration=6.0",
                  *(a for s in sets for a in ("--set", s)), "--output", str(out), timeout=300)
    assert r.returncode == 0, r.stderr
    log = read_cycles(str(out), ["t", "u", "flags"])
    t, u, flags = log.data[:, 0], log.data[:, 1], log.data[:, 2].astype(int)
    sel = (t >= 2.0) & ((flags & 32) == 0)
    return u[sel], float(np.median(np.diff(t)))


@pytest.mark.slow
def test_the_notch_takes_the_36_hz_line_out_of_the_main_jobs_command(tmp_path):
    """configs/sim.yaml (sine, tF = 2 s) for 6 s through epneu-run --fast: u's 20-45 Hz band after
    tF (the load cylinder's line at 36.2 Hz) with the notch at the carriage's mode (30.1 Hz, the
    design's width and depth) at most half of what it is without (measured 0.73 -> 0.23 V rms on
    the 10 s run, docs/control.md "Round 6c"); and u above 10 Hz lower too."""
    u0, dt = _main_job_u(tmp_path, "off", "controller.cascade.notch_hz=0")
    u1, _ = _main_job_u(tmp_path, "notch", "controller.cascade.notch_hz=30.1")
    band0, band1 = _band_rms(u0, dt, 20.0, 45.0), _band_rms(u1, dt, 20.0, 45.0)
    assert band0 > 0.5          # the line is there without the notch
    assert band1 < 0.5 * band0
    assert _band_rms(u1, dt, 10.0, 499.0) < 0.8 * _band_rms(u0, dt, 10.0, 499.0)


# --- the friction flip with the notch on -------------------------------------------------------------
def _main_job_controller(*sets):
    from epneu_rt.control.controller import build_controller

    return build_controller(config.load(["configs/sim.yaml"], list(sets), typed=False))


@pytest.mark.parametrize("notch", [False, True])
def test_with_the_notch_a_rebound_against_the_wanted_motion_is_not_read_as_the_last_slide(notch):
    """flip_target last_slide (the main job): the load the last slide saw is F_hat - F_f(v_hat)
    while |v_hat| > SLIDE_FACTOR stick_velocity. With the notch the carriage rings after a slip
    and rebounds against the wanted motion for a few ms, F_f(v) turned round while F_hat has
    not followed (docs/control.md, "Round 6c"): that is not read. Without the notch, as before."""
    from epneu_rt.control.cascade import SLIDE_FACTOR
    from epneu_rt.control.model import friction_force

    ctl = _main_job_controller(f"controller.cascade.notch_hz={30.1 if notch else 0.0}")
    v = 1.5 * SLIDE_FACTOR * ctl.stick_velocity
    F_f = friction_force(v, ctl.f_coulomb, ctl.f_static, ctl.f_stribeck, ctl.f_smoothing)[0]
    ctl._friction_flip(100.0, 400.0, -v, -1e-3)          # sliding along the wanted motion (-y)
    assert ctl.F_load_slide == pytest.approx(400.0 + F_f)
    ctl._friction_flip(100.0, 300.0, +v, -1e-3)          # a rebound (+y) against it
    if notch:
        assert ctl.F_load_slide == pytest.approx(400.0 + F_f)
    else:
        assert ctl.F_load_slide == pytest.approx(300.0 - F_f)


@pytest.mark.parametrize("notch", [False, True])
def test_with_the_notch_a_reversal_met_while_slipping_flips_at_the_first_stuck_cycle(notch):
    """The flip fires at a reversal of the wanted velocity while the piston sticks. A reversal
    that comes during a slip: with the notch kept for STICK_HOLD_S and flipped at the first
    stuck cycle (the breakaway towards the new direction from the last slide's load); without
    it let go, as before."""
    ctl = _main_job_controller(f"controller.cascade.notch_hz={30.1 if notch else 0.0}")
    sv = ctl.stick_velocity
    ctl._friction_flip(100.0, 400.0, -4 * sv, -1e-3)     # sliding towards -y: the load seen
    load = ctl.F_load_slide
    assert ctl._friction_flip(100.0, 400.0, -2 * sv, +1e-4) == 100.0   # the reversal, still moving
    assert not ctl.stuck
    got = ctl._friction_flip(100.0, 380.0, 0.0, +2e-4)   # the next cycle, stuck
    if notch:
        assert ctl.stuck
        assert got == pytest.approx(100.0 - 380.0 + load + ctl.f_static)
    else:
        assert not ctl.stuck and got == 100.0
    # past STICK_HOLD_S the kept reversal is gone
    ctl2 = _main_job_controller(f"controller.cascade.notch_hz={30.1 if notch else 0.0}")
    ctl2._friction_flip(100.0, 400.0, -4 * sv, -1e-3)
    ctl2._friction_flip(100.0, 400.0, -2 * sv, +1e-4)
    for _ in range(ctl2.hold_cycles):
        ctl2._friction_flip(100.0, 400.0, 2 * sv, +2e-4)
    assert ctl2._friction_flip(100.0, 380.0, 0.0, +2e-4) == 100.0 and not ctl2.stuck

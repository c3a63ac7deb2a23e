"""Differentiator and super-twisting observer."""
import math
import warnings

import pytest

from epneu_rt.errors import DesignError
from epneu_rt.control.estimators import (ExactStates, GainConditionWarning, LevantDifferentiator,
                                 SuperTwistingObserver, gain_condition)
from hal.base import Measurement

TAU = 1e-3


def _m(t, y, v=math.nan, a=math.nan):
    return Measurement(t, 0, y, 5e5, 5e5, v, a)


def test_levant_on_sine_without_noise():
    """0.04 sin t, 1 ms: velocity error <= 1e-5 m/s, acceleration <= 1e-2 m/s^2 after the transient."""
    d = LevantDifferentiator(L=1.0)
    d.reset(_m(0.0, 0.0))
    ev, ea = 0.0, 0.0
    for k in range(10000):
        t = k * TAU
        y, v, a = d.step(_m(t, 0.04 * math.sin(t)), TAU)
        if t >= 2.0:
            ev = max(ev, abs(v - 0.04 * math.cos(t)))
            ea = max(ea, abs(a + 0.04 * math.sin(t)))
    assert ev <= 1e-5
    assert ea <= 1e-2


def test_levant_with_quantisation_error_scales_with_L():
    """With a 1 um quantum the error is set by (eps/L)^(1/3): bounded, not exploding."""
    d = LevantDifferentiator(L=10.0)
    d.reset(_m(0.0, 0.0))
    ev = 0.0
    for k in range(5000):
        t = k * TAU
        y = round(0.04 * math.sin(t) / 1e-6) * 1e-6
        _, v, _ = d.step(_m(t, y), TAU)
        if t > 1.0:
            ev = max(ev, abs(v - 0.04 * math.cos(t)))
    assert ev < 5e-3


def test_levant_rejects_bad_L():
    with pytest.raises(DesignError):
        LevantDifferentiator(0.0)


def test_exact_states_need_ideal_sensors():
    with pytest.raises(DesignError, match="ideal"):
        ExactStates().reset(_m(0.0, 0.0))
    e = ExactStates()
    e.reset(_m(0.0, 0.0, 0.1, 0.2))
    assert e.step(_m(0.0, 0.01, 0.1, 0.2), TAU) == (0.01, 0.1, 0.2)


def _observe(obs, delta, n=3000, printed_sign=False):
    """Jerk channel x3' = ubar + Delta(t) with ubar = 0 (observer only); returns max |Delta_hat - Delta| late."""
    x3 = 0.0
    obs.reset((0.0, 0.0, 0.0))
    err = 0.0
    for k in range(1, n):
        t = k * TAU
        # exact integration of x3 over one step: Delta sampled finely
        x3 += sum(delta(t - TAU + (i + 0.5) * TAU / 20) for i in range(20)) * TAU / 20
        est = obs.step((0.0, 0.0, x3), 0.0, TAU)
        if not math.isfinite(est):
            return math.inf
        if t > 1.0:
            err = max(err, abs(est - delta(t)))
    return err


def test_observer_tracks_disturbance_implicit():
    obs = SuperTwistingObserver(100.0, 100.0, G=(0.0, 0.0, 1.0), rho=40.0, discretisation="implicit")
    err = _observe(obs, lambda t: 74.0 * math.cos(0.5 * t) + 10.0)
    assert err < 1.0  # m/s^3, against an amplitude of 84


def test_observer_paper_gains_track_large_disturbance():
    obs = SuperTwistingObserver(700.0, 1000.0, G=(0.0, 0.0, 1.0), rho=900.0, discretisation="implicit")
    err = _observe(obs, lambda t: 2160.0 * math.sin(0.5 * t + 0.1))
    assert err < 5.0


def test_implicit_has_no_discretisation_chattering_explicit_has():
    """With a constant disturbance the implicit estimate settles exactly; explicit chatters ~ (k1 tau)^2."""
    def ripple(disc):
        obs = SuperTwistingObserver(700.0, 1000.0, G=(0.0, 0.0, 1.0), rho=None, discretisation=disc)
        x3, vals = 0.0, []
        obs.reset((0.0, 0.0, 0.0))
        for k in range(1, 3000):
            x3 += 50.0 * TAU
            vals.append(obs.step((0.0, 0.0, x3), 0.0, TAU))
        tail = vals[-500:]
        return max(tail) - min(tail)
    assert ripple("implicit") < 1e-9
    assert ripple("explicit") > 1.0


def test_mixed_sign_of_eqs_11_12_drifts_corrected_converges():
    """Erratum 2. Eq. (12) needs z = k1|e|^0.5 sign e + nu1 with nu1' = +k2 sign e (implemented).
    Taking z from (11) (``- nu1``) with nu1' from (12)'s definition of nu (``+k2``) makes nu
    integrate the wrong way: nu' = G B Delta' + k2 sign e, and the estimate drifts away without bound.
    (Eq. (11) read alone, -nu1 with nu1' = -k2 sign e, is the corrected form with nu1 -> -nu1.)
    """
    k1, k2, n = 100.0, 100.0, 10000
    delta = lambda t: 20.0 * math.sin(0.5 * t)

    def mixed():
        s_hat, nu1, x3, errs = 0.0, 0.0, 0.0, []
        for k in range(1, n):
            t = k * TAU
            x3 += delta(t) * TAU
            e = x3 - s_hat
            sg = math.copysign(1.0, e) if e else 0.0
            nu1 += TAU * k2 * sg
            z = k1 * math.sqrt(abs(e)) * sg - nu1
            s_hat += TAU * z
            errs.append(abs(z - delta(t)))
        return errs

    errs = mixed()
    assert errs[-1] > 10.0 and errs[-1] > 1.5 * errs[n // 2]  # half the amplitude, and growing
    obs = SuperTwistingObserver(k1, k2, G=(0.0, 0.0, 1.0), rho=None, discretisation="implicit")
    assert _observe(obs, delta, n=n) < 0.5


def test_gain_condition_13():
    assert gain_condition(100, 100, 40) == []
    assert any("k2" in p for p in gain_condition(100, 30, 40))
    assert any("k1" in p for p in gain_condition(10, 100, 40))
    with pytest.warns(GainConditionWarning, match="gain condition"):
        SuperTwistingObserver(10.0, 100.0, G=(0.0, 0.0, 1.0), rho=40.0, discretisation="implicit")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SuperTwistingObserver(100.0, 100.0, G=(0.0, 0.0, 1.0), rho=40.0, discretisation="implicit")


def test_observer_refuses_gb_zero():
    with pytest.raises(DesignError, match="G B"):
        SuperTwistingObserver(100, 100, G=(1.0, 1.0, 0.0), rho=None, discretisation="implicit")


def test_observer_general_G_estimates_disturbance():
    """G = [g1 g2 1]: s = G x, the estimate is still Delta (eq. 15 divides by G B)."""
    obs = SuperTwistingObserver(100.0, 100.0, G=(2.0, 3.0, 1.0), rho=None, discretisation="implicit")
    obs.reset((0.0, 0.0, 0.0))
    x1 = x2 = x3 = 0.0
    est = 0.0
    for k in range(1, 4000):
        d = 20.0 + 5.0 * math.sin(k * TAU)
        x1 += TAU * x2
        x2 += TAU * x3
        x3 += TAU * d
        est = obs.step((x1, x2, x3), 0.0, TAU)
    assert est == pytest.approx(20.0 + 5.0 * math.sin(3999 * TAU), abs=0.5)

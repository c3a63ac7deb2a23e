"""research/cascade_stribeck.py: the Stribeck drop's peak error on the linearised cascade,
checked against what the loop must give (its static deflection, the limits of the lag)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest

import cascade_stribeck as cs
from epneu_rt.control.cascade import cascade_gains

GAINS = cascade_gains(15.0, 7.0, 0.3, cs.M, cs.BV, 71.7e3, 0.0)[:3]


def test_the_frozen_drop_settles_at_the_loops_static_stiffness_after_an_overshoot():
    k_f, k_p, k_d = GAINS
    dF = 30.14
    static = dF / (cs.M * k_p)
    peak = cs.drop_response(k_f, k_p, k_d, 71.7e3, dF, t_end=2.0)
    # the air-spring mode is damped at 0.3: an overshoot past the static deflection, not a large one
    assert static < peak < 1.5 * static
    assert peak == pytest.approx(1.711e-3, rel=2e-3)     # docs/control.md, "Round 3"


def test_feeding_the_drop_forward_helps_less_as_its_lag_grows_and_never_more_than_all():
    k_f, k_p, k_d = GAINS
    frozen = cs.drop_response(k_f, k_p, k_d, 71.7e3, 30.14)
    peaks = [cs.drop_response(k_f, k_p, k_d, 71.7e3, 30.14, tau) for tau in (1e-4, 0.002, 0.01, 0.05)]
    assert peaks == sorted(peaks) and peaks[-1] < frozen
    # with no lag at all the drop still goes through the force loop's own k_f: not 0
    assert 0.1 * frozen < peaks[0] < peaks[1]


def test_the_peak_scales_with_the_drop():
    k_f, k_p, k_d = GAINS
    assert cs.drop_response(k_f, k_p, k_d, 71.7e3, 60.0) == pytest.approx(
        2.0 * cs.drop_response(k_f, k_p, k_d, 71.7e3, 30.0), rel=1e-9)

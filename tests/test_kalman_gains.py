"""The Kalman estimator's steady-state gains kept per process (control/kalman.py ``_GAINS``): a
sweep's worker builds the same filter for every run; the DARE is solved once, and the kept
solution is the fresh one, bit for bit."""
from __future__ import annotations

import pytest

from epneu_rt.control import kalman
from epneu_rt.control.kalman import KalmanEstimator
from epneu_rt.errors import DesignError

BASE = dict(mass=4.0, friction=50.0, area=0.0045, period=1e-3, q_force_rate=1.279276e+08,
            q_pneumatic=2.524429e+08, r_position=1.344176e-06, r_pressure=300.0)


def _numbers(est):
    return ([est._a00, est._a01, est._a02, est._a03, est._a04, est._a05, est._a10, est._a11, est._a12, est._a13,
             est._a14, est._a15, est._a23, est._a45], est.gain, est.P_prior.tobytes())


def test_a_second_filter_takes_the_kept_gains_equal_to_a_fresh_solve():
    kalman._GAINS.clear()
    first = KalmanEstimator(**BASE)
    assert len(kalman._GAINS) == 1
    second = KalmanEstimator(**BASE)
    assert len(kalman._GAINS) == 1                         # not solved again
    assert second.P_prior is first.P_prior                 # the same kept solution
    kalman._GAINS.clear()
    fresh = KalmanEstimator(**BASE)                        # solved again from scratch
    assert fresh.P_prior is not first.P_prior
    assert _numbers(second) == _numbers(fresh)             # bit for bit
    with pytest.raises(ValueError):                        # shared: nobody may write into it
        first.P_prior[0, 0] = 1.0


@pytest.mark.parametrize("key", ["mass", "friction", "area", "period", "q_force_rate", "q_pneumatic",
                                 "r_position", "r_pressure"])
def test_every_number_of_the_filter_is_in_the_key(key):
    kalman._GAINS.clear()
    a = KalmanEstimator(**BASE)
    b = KalmanEstimator(**{**BASE, key: BASE[key] * 1.5})
    assert len(kalman._GAINS) == 2
    assert _numbers(a) != _numbers(b)
    kalman._GAINS.clear()
    assert _numbers(KalmanEstimator(**{**BASE, key: BASE[key] * 1.5})) == _numbers(b)


def test_a_failed_solve_is_not_kept_and_the_store_is_bounded(monkeypatch):
    kalman._GAINS.clear()
    real = kalman._steady_state

    def failing(*a):
        raise DesignError("kalman estimator: no steady-state solution (test)")

    monkeypatch.setattr(kalman, "_steady_state", failing)
    with pytest.raises(DesignError):
        KalmanEstimator(**BASE)
    assert not kalman._GAINS
    monkeypatch.setattr(kalman, "_steady_state", real)
    for k in range(kalman.GAINS_KEPT + 5):
        KalmanEstimator(**{**BASE, "mass": 3.0 + 0.01 * k})
    assert len(kalman._GAINS) == kalman.GAINS_KEPT

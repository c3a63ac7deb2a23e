"""References: derivatives up to the third, checked by finite differences."""
import pytest

from epneu_rt.control import reference as ref


@pytest.mark.parametrize("r", [
    ref.Sine(0.04, 1.0, 0.0, 0.0), ref.Sine(0.02, 3.0, offset=0.01, phase=0.4),
    ref.Constant(0.04), ref.SmoothStep(0.0, 0.04, 0.5, 2.0), ref.SmoothStep(0.03, -0.02, 0.0, 0.7),
])
def test_derivatives_by_finite_difference(r):
    h = 1e-5
    for t in (0.1, 0.3, 0.9, 1.3, 2.0, 2.49, 3.5):  # off the smooth steps' end points (cusps of y'''')
        y = r.at(t)
        yp, ym = r.at(t + h), r.at(t - h)
        for i in range(3):
            fd = (yp[i] - ym[i]) / (2 * h)
            assert y[i + 1] == pytest.approx(fd, rel=1e-5, abs=1e-6), (type(r).__name__, t, i)


def test_smooth_step_ends_at_rest():
    r = ref.SmoothStep(0.0, 0.04, 1.0, 2.0)
    assert r.at(0.5) == (0.0, 0.0, 0.0, 0.0)
    assert r.at(1.0) == (0.0, 0.0, 0.0, 0.0)
    assert r.at(3.0) == (0.04, 0.0, 0.0, 0.0)
    y, yd, ydd, yddd = r.at(2.0)
    assert y == pytest.approx(0.02)
    # continuity of all derivatives at the ends
    for t in (1.0 + 1e-6, 3.0 - 1e-6):
        assert max(abs(v) for v in r.at(t)[1:]) < 1e-5


def test_sine_matches_paper_initial_state():
    y, yd, ydd, _ = ref.Sine(0.04, 1.0, 0.0, 0.0).at(0.0)
    assert (y, yd, ydd) == (0.0, 0.04, -0.0)


def test_from_config():
    assert isinstance(ref.from_config({"kind": "constant", "value": 0.01}), ref.Constant)
    assert ref.from_config({"kind": "sine", "amplitude": 0.1, "omega": 2.0, "offset": 0.0,
                            "phase": 0.0}).at(0.0)[1] == pytest.approx(0.2)

"""research/cascade_brake.py: the slip brake's analysis behind docs/control.md's "Round 6d":
with K_b = 0 its linear law is research/loaded_loop.py's cascade, any continuous brake
destabilises the main job's loop, one slip shrinks with K_b (less than without the path's lag),
and the choice of K_b on the main job."""
import os
import sys
import warnings

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.dirname(HERE))
import cascade_breakaway_bound as bb  # noqa: E402
import cascade_brake as cb  # noqa: E402

pytest.importorskip("control")
from epneu_rt import config  # noqa: E402

MAIN = os.path.join(ROOT, "configs", "sim.yaml")


@pytest.fixture(scope="module")
def cfg():
    return config.load(MAIN)


def test_without_the_brake_the_law_is_loaded_loops_cascade(cfg):
    import loaded_loop as ll
    import loop_analysis as la

    b = la.bench_from_config(cfg)
    op = la.operating_point(b, 0.0, 0.0)
    g = ll.cascade_gains_from_config(cfg, op)
    ref = ll.cascade_controller(g)
    for hold in (False, True):
        C = cb.brake_controller(g, 0.0, hold)
        for a, r in ((C.A, ref.A), (C.B, ref.B), (C.C, ref.C), (C.D, ref.D)):
            assert np.array_equal(np.asarray(a), np.asarray(r))


def test_a_continuous_brake_destabilises_the_main_jobs_loop(cfg):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rest = cb.brake_margins(cfg, 0.0, True)
        braked = cb.brake_margins(cfg, 100e3, True)
    assert rest[0].stable and not braked[0].stable
    assert 1.03 < braked[2] < 1.06          # the growth per cycle the choice is made from
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cb.choose_k_b(cfg, out=open(os.devnull, "w")) == 100e3


def test_one_slip_shrinks_with_the_brake_but_the_paths_lag_takes_most_of_it():
    Fc, Fs, vs, k_air, mass = 60.0, 90.0, 0.01, bb.K_AIR0, 3.4
    none = cb.one_slip(Fc, Fs, vs, k_air, 300.0, 0.0, mass=mass)
    assert none == pytest.approx(bb.held(Fc, Fs, vs, k_air, 300.0))     # K_b = 0: the bound's "held"
    slips = [cb.one_slip(Fc, Fs, vs, k_air, 300.0, k, threshold=0.005, mass=mass) for k in (40e3, 100e3, 200e3)]
    assert none > slips[0] > slips[1] > slips[2]
    ideal = cb.one_slip(Fc, Fs, vs, k_air + 100e3, 300.0, 0.0, mass=mass)
    assert ideal < 0.6 * slips[1]          # the same stiffness without lag: much less slip
    assert bb.M == 3.4                     # the model's mass restored

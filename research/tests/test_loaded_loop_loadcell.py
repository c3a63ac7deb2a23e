"""research/loaded_loop_loadcell.py: its linear cascade with the load cell against epneu-rt's own
ForceCascade (load_force measured) stepped with small signals, and the corner it picks."""
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np

import loaded_loop as ll
import loaded_loop_loadcell as lc
import loop_analysis as la

ROOT = Path(__file__).resolve().parents[2]
T = 1e-3


def _cfg(*sets):
    from epneu_rt import config

    # the main job before round 6c: this linear model has no notch
    return config.load(str(ROOT / "configs" / "sim.yaml"), ["controller.cascade.notch_hz=0", *sets])


def test_the_linear_cascade_with_the_load_cell_is_the_real_controller_for_small_signals():
    """Friction values 0 (no flip), reference 0 (the desired motion at rest), load_force
    measured: epneu_rt's ForceCascade against cascade_controller_measured() for small
    (y, p_P, p_N, F_meas) perturbations about the operating point."""
    from epneu_rt.control.controller import build_controller
    from hal.base import Measurement

    cfg = _cfg("reference={kind: constant, value: 0.0}", "controller.compensation.coulomb_friction=0",
               "controller.compensation.static_friction=0", "controller.cascade.load_force=measured")
    b = la.bench_from_config(cfg)
    op = la.operating_point(b)
    g = ll.cascade_gains_from_config(cfg, op)
    C = lc.cascade_controller_measured(g, lc.filter_gain(cfg["controller"]["cascade"]["load_force_filter_hz"], T))
    ctl = build_controller(cfg)
    ctl.arm(0.0, Measurement(0.0, 0, op.y, op.p_P, op.p_N, math.nan, math.nan, op.y, 0.0))
    rng = np.random.default_rng(3)
    n = 400
    dm = np.column_stack([1e-7 * rng.standard_normal(n).cumsum(), 20.0 * rng.standard_normal(n),
                          20.0 * rng.standard_normal(n), 0.5 * rng.standard_normal(n).cumsum()])
    u_real = np.array([ctl.step(k * T, Measurement(k * T, k, op.y + dm[k, 0], op.p_P + dm[k, 1], op.p_N + dm[k, 2],
                                                   math.nan, math.nan, op.y, dm[k, 3])) for k in range(n)])
    x = np.zeros(C.nstates)
    u_lin = np.empty(n)
    for k in range(n):
        u_lin[k] = (C.C @ x + C.D @ dm[k])[0]
        x = C.A @ x + C.B @ dm[k]
    assert np.abs(u_real).max() > 1e-3
    assert np.abs(u_real - u_lin).max() <= 1e-3 * np.abs(u_real).max()
    # the load cell's path is in it: without the F_meas input the two differ
    x = np.zeros(C.nstates)
    u_no = np.empty(n)
    for k in range(n):
        d = dm[k] * np.array([1.0, 1.0, 1.0, 0.0])
        u_no[k] = (C.C @ x + C.D @ d)[0]
        x = C.A @ x + C.B @ d
    assert np.abs(u_real - u_no).max() > 0.05 * np.abs(u_real).max()


def test_feeding_the_load_forward_damps_the_mode_and_the_corner_is_30_hz():
    cfg = _cfg()
    res = lc.rows(cfg)
    by = {r[0]: r for r in res}
    today, raw = by[0.0], by[math.inf]
    assert today[2].stable and raw[2].stable
    assert raw[4][1] > 3.0 * today[4][1]                    # the >= 15 Hz mode's damping
    assert raw[6][0] < today[6][0]                          # the +150 N step's peak
    assert lc.pick_corner(res, 2.0, float(cfg["sensors"]["pressure_noise"])) == 30.0

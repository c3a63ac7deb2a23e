"""Design math: the paper's numbers, exactness of the terminal constraint, bad input."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from epneu_rt.control import design as dm
from epneu_rt.errors import DesignError

PAPER_M = np.array([[2.414, 2.414, 1.000], [2.414, 4.828, 2.414], [1.000, 2.414, 2.414]])


def sig4(x):
    return float(f"{x:.4g}")


def test_riccati_reproduces_paper_M():
    M = dm.riccati([1, 1, 1])
    assert np.allclose(M, M.T)
    # 4 significant digits, as printed
    assert [[sig4(v) for v in row] for row in M] == PAPER_M.tolist()
    # and it solves the CARE
    A, B = dm.A, dm.B
    res = M @ A + A.T @ M - M @ B @ B.T @ M + np.eye(3)
    assert np.abs(res).max() < 1e-10


@pytest.mark.parametrize("x0, expected", [
    ([0.0, -0.04, 0.0], [0.9079, 0.8989, 0.2791]),   # sinusoidal reference
    ([-0.04, 0.0, 0.0], [0.9485, 0.9079, 0.2709]),   # constant reference
])
def test_initial_costate_reproduces_paper(x0, expected):
    d0 = dm.initial_costate(dm.riccati([1, 1, 1]), 2.0, x0)
    assert [sig4(v) for v in d0] == expected


@pytest.mark.parametrize("tf", [0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0])
@pytest.mark.parametrize("x0", [[0.0, -0.04, 0.0], [-0.04, 0.0, 0.0], [0.01, 0.02, -0.3]])
def test_nominal_reaches_origin_at_tf(tf, x0):
    M = dm.riccati([1, 1, 1])
    d0 = dm.initial_costate(M, tf, x0)
    Ac = dm.closed_loop(M)
    BBt = dm.B @ dm.B.T

    # independent check: integrate x' = Ac x + B B' delta, delta' = -Ac' delta numerically
    def rhs(t, z):
        return np.concatenate([Ac @ z[:3] + BBt @ z[3:], -Ac.T @ z[3:]])

    sol = solve_ivp(rhs, (0, tf), np.concatenate([x0, d0]), method="DOP853", rtol=1e-13, atol=1e-15)
    assert np.abs(sol.y[:3, -1]).max() < 1e-9
    # the exact discrete propagation used at run time gives the same
    assert np.abs(dm.simulate_nominal(M, tf, x0, 1e-3)).max() < 1e-9


def test_nominal_trajectory_exact_discretisation_and_after_tf():
    M = dm.riccati([1, 1, 1])
    traj = dm.NominalTrajectory(M, 2.0, [0.0, -0.04, 0.0], 1e-3)
    s = traj.sample(2500)
    assert s[0, 1:4].tolist() == [0.0, -0.04, 0.0]
    # u* = -B'M x* + B'delta at t = 0
    assert s[0, 4] == pytest.approx(-(M[2] @ [0.0, -0.04, 0.0]) + traj.delta0[2], rel=1e-12)
    assert np.abs(s[2000, 1:4]).max() < 1e-9            # x*(tF) = 0
    assert np.all(s[2001:, 1:] == 0.0)                   # after tF nothing moves
    # the nominal input is consistent with x3*: integrating u* (trapezoid) reproduces x3*
    u = s[:2001, 4]
    x3 = np.concatenate([[0.0], np.cumsum(0.5 * (u[1:] + u[:-1])) * 1e-3])
    assert np.abs(x3[:2000] - s[:2000, 3]).max() < 1e-5 * np.abs(s[:2000, 3]).max()


def test_lqr_gain_matches_riccati_last_row():
    q = [1e6, 1e4, 1e2]
    K = dm.lqr_gain(q)
    assert np.allclose(K, dm.riccati(q)[2])
    assert np.all(np.linalg.eigvals(dm.A - dm.B @ K[None, :]).real < 0)


@pytest.mark.parametrize("tf", [0.0, -1.0, float("nan"), float("inf"), "two"])
def test_bad_tf_raises(tf):
    with pytest.raises(DesignError, match="tF"):
        dm.initial_costate(dm.riccati([1, 1, 1]), tf, [0, -0.04, 0])


@pytest.mark.parametrize("q, match", [
    ([1, -1, 1], "positive semi-definite"),
    ([[1, 2, 0], [0, 1, 0], [0, 0, 1]], "symmetric"),
    ([1, 1], "3 diagonal"),
    ([1, float("nan"), 1], "finite"),
    ([[1, 0, 0], [0, -2, 0], [0, 0, 1]], "positive semi-definite"),
])
def test_bad_q_raises(q, match):
    with pytest.raises(DesignError, match=match):
        dm.riccati(q)


def test_q_zero_position_weight_has_no_stabilising_solution():
    with pytest.raises(DesignError):
        dm.riccati([0, 0, 0])


def test_singular_gramian_raises():
    with pytest.raises(DesignError, match="singular"):
        dm.initial_costate(dm.riccati([1, 1, 1]), 1e-6, [0, -0.04, 0])


def test_design_error_is_value_error():
    assert issubclass(DesignError, ValueError)

r"""Design math for the predefined-time nominal control, as pure functions.

The nominal system is the chain of three integrators of eq. (6),
:math:`\dot x = A x + B \bar u`, :math:`x = [\sigma, \dot\sigma, \ddot\sigma]^T`.
Theorem 1 / eq. (14):

.. math::

    0 = M A + A^T M - M B B^T M + Q, \quad A_c = A - B B^T M \\
    u_n = -B^T M x + B^T \delta(t), \quad \dot\delta = -A_c^T \delta \\
    x(t_F) = e^{A_c t_F} x_0 + W \delta(0) = 0
    \;\Rightarrow\; \delta(0) = -W^{-1} e^{A_c t_F} x_0, \\
    W = \int_0^{t_F} e^{A_c (t_F - s)} B B^T e^{-A_c^T s} ds

``W`` comes from one matrix exponential of the block matrix
``H = [[A_c, B B^T], [0, -A_c^T]]``: ``expm(H t) = [[e^{A_c t}, W(t)], [0, e^{-A_c^T t}]]``.
The same block exponential at the loop period gives the exact discrete
propagation of (x*, delta), used by :class:`NominalTrajectory`.

Example::

    >>> M = riccati([1, 1, 1])
    >>> delta0 = initial_costate(M, 2.0, [0.0, -0.04, 0.0])   # [0.9079, 0.8989, 0.2791]
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm, solve_continuous_are

from ..errors import DesignError

A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
B = np.array([[0.0], [0.0], [1.0]])


def _weight(q, name="Q") -> np.ndarray:
    """A 3-vector (diagonal) or 3x3 symmetric PSD matrix -> 3x3 array."""
    q = np.array(q, dtype=float, ndmin=1)
    if q.shape == (3,):
        q = np.diag(q)
    if q.shape != (3, 3):
        raise DesignError(f"{name} must be 3 diagonal weights or a 3x3 matrix, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise DesignError(f"{name} must be finite")
    if not np.allclose(q, q.T, atol=1e-12 * max(1.0, np.abs(q).max())):
        raise DesignError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(q)
    if eig.min() < -1e-12 * max(1.0, eig.max()):
        raise DesignError(f"{name} must be positive semi-definite (smallest eigenvalue {eig.min():.3g})")
    return q


_RICCATI: dict = {}       # (shape, bytes of q) -> M: a sweep's worker designs the same Q per run
RICCATI_KEPT = 32


def riccati(q) -> np.ndarray:
    """M solving 0 = MA + A'M - MBB'M + Q (R = 1) for the integrator chain (a new array; the
    solutions of the last :data:`RICCATI_KEPT` weights are kept: the same q gives the same M,
    bit for bit, without solving again)."""
    qa = np.array(q, dtype=float, ndmin=1)
    key = (qa.shape, qa.tobytes())
    M = _RICCATI.get(key)
    if M is None:
        M = _RICCATI[key] = _solve_riccati(q)
        while len(_RICCATI) > RICCATI_KEPT:
            del _RICCATI[next(iter(_RICCATI))]
    return M.copy()


def _solve_riccati(q) -> np.ndarray:
    Q = _weight(q)
    try:
        M = solve_continuous_are(A, B, Q, np.eye(1))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"Riccati equation has no stabilising solution for Q={Q.tolist()}: {exc}") from None
    M = 0.5 * (M + M.T)
    if np.linalg.eigvals(A - B @ B.T @ M).real.max() >= 0.0:
        # e.g. Q = 0: (Q, A) not detectable, the returned M does not stabilise the chain
        raise DesignError(f"Riccati equation has no stabilising solution for Q={Q.tolist()} "
                          "(the position must be weighted: (Q, A) detectable)")
    return M


def lqr_gain(q) -> np.ndarray:
    """Row vector K = B'M of the LQ state feedback u = -K x (R = 1)."""
    return (B.T @ riccati(q)).ravel()


def closed_loop(M) -> np.ndarray:
    return A - B @ B.T @ np.asarray(M, dtype=float)


def _block(M, t) -> np.ndarray:
    Ac = closed_loop(M)
    H = np.zeros((6, 6))
    H[:3, :3] = Ac
    H[:3, 3:] = B @ B.T
    H[3:, 3:] = -Ac.T
    return expm(H * t)


def gramian(M, tf) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A_c tF}, W(tF)) for the terminal-constraint problem."""
    tf = _check_tf(tf)
    E = _block(M, tf)
    return E[:3, :3], E[:3, 3:]


def _check_tf(tf) -> float:
    try:
        tf = float(tf)
    except (TypeError, ValueError):
        raise DesignError(f"tF must be a number, got {tf!r}") from None
    if not np.isfinite(tf) or tf <= 0.0:
        raise DesignError(f"tF must be > 0 s, got {tf!r}")
    return tf


def initial_costate(M, tf, x0) -> np.ndarray:
    """delta(0) such that the nominal closed loop reaches x(tF) = 0 from x0."""
    x0 = np.array(x0, dtype=float).reshape(3)
    if not np.all(np.isfinite(x0)):
        raise DesignError(f"x(0) must be finite, got {x0.tolist()}")
    Phi, W = gramian(M, tf)
    cond = np.linalg.cond(W)
    if not np.isfinite(cond) or cond > 1e14:
        raise DesignError(f"Gramian W(tF={tf}) is singular (condition number {cond:.3g})")
    return -np.linalg.solve(W, Phi @ x0)


class NominalTrajectory:
    """Exact discrete propagation of the nominal x*(t), delta(t) and u*(t).

    Step k gives the values at t = k*period. For t > tF: delta is switched
    off (eq. 14) and x* = 0, u* = 0 (x*(tF) = 0 by construction).
    Plain floats per step (a 6x6 matrix-vector product unrolled by hand is
    cheaper than numpy for one vector, and ~5x cheaper than the same sums as
    generator expressions; the additions run in the same order, left to right,
    so the values are the same).
    """

    def __init__(self, M, tf: float, x0, period: float):
        self.M = np.asarray(M, dtype=float)
        self.tf = _check_tf(tf)
        if not period > 0:
            raise DesignError(f"period must be > 0, got {period!r}")
        self.period = float(period)
        self.x0 = np.array(x0, dtype=float).reshape(3)
        self.delta0 = initial_costate(self.M, self.tf, self.x0)
        self._E = [list(map(float, row)) for row in _block(self.M, self.period)]
        self._Ef = tuple(e for row in self._E for e in row)  # row-major, for advance()
        self._m3 = [float(v) for v in self.M[2]]  # B'M
        self.reset()

    def reset(self) -> None:
        self.k = 0
        self.state = [*map(float, self.x0), *map(float, self.delta0)]
        self._n_tf = int(round(self.tf / self.period))

    def values(self):
        """(x1*, x2*, x3*, u*) at the current step."""
        s = self.state
        if self.k > self._n_tf:
            return 0.0, 0.0, 0.0, 0.0
        m = self._m3
        u = -(m[0] * s[0] + m[1] * s[1] + m[2] * s[2]) + s[5]
        return s[0], s[1], s[2], u

    def advance(self):
        if self.k <= self._n_tf:  # past tF nothing moves (and delta would grow unboundedly)
            s0, s1, s2, s3, s4, s5 = self.state
            (e00, e01, e02, e03, e04, e05, e10, e11, e12, e13, e14, e15,
             e20, e21, e22, e23, e24, e25, e30, e31, e32, e33, e34, e35,
             e40, e41, e42, e43, e44, e45, e50, e51, e52, e53, e54, e55) = self._Ef
            self.state = [e00 * s0 + e01 * s1 + e02 * s2 + e03 * s3 + e04 * s4 + e05 * s5,
                          e10 * s0 + e11 * s1 + e12 * s2 + e13 * s3 + e14 * s4 + e15 * s5,
                          e20 * s0 + e21 * s1 + e22 * s2 + e23 * s3 + e24 * s4 + e25 * s5,
                          e30 * s0 + e31 * s1 + e32 * s2 + e33 * s3 + e34 * s4 + e35 * s5,
                          e40 * s0 + e41 * s1 + e42 * s2 + e43 * s3 + e44 * s4 + e45 * s5,
                          e50 * s0 + e51 * s1 + e52 * s2 + e53 * s3 + e54 * s4 + e55 * s5]
        self.k += 1

    def sample(self, n: int) -> np.ndarray:
        """Array (n, 5): t, x1*, x2*, x3*, u* for steps 0..n-1 (restarts the trajectory)."""
        self.reset()
        out = np.empty((n, 5))
        for i in range(n):
            out[i, 0] = self.k * self.period
            out[i, 1:] = self.values()
            self.advance()
        self.reset()
        return out


def simulate_nominal(M, tf, x0, period=1e-3):
    """Propagate the integrator chain under u = -B'Mx + B'delta(t) to tF; return x(tF)."""
    traj = NominalTrajectory(M, tf, x0, period)
    n = int(round(tf / period))
    for _ in range(n):
        traj.advance()
    return np.array(traj.state[:3])


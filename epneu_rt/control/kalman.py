"""Model-based state estimator: a steady-state Kalman filter on (y, v, P, dP/dt, F, dF/dt)
measuring the position y and the pneumatic force P = S (p_P - p_N).

Same interface as the estimators in :mod:`epneu_rt.control.estimators`::

    est.reset(m)               # at arming
    y, v, a = est.step(m, dt)  # every cycle

Model (the mechanical line of eq. (1); the pneumatic force P and the external force F
are both integrated random walks, i.e. their second derivatives are white noise)::

    dy/dt  = v
    dv/dt  = (P - b_v v - F) / M
    dP/dt  = P',   dP'/dt = w_P,   E[w_P(t) w_P(s)] = q_pneumatic  * delta(t - s)   (N^2/s^3)
    dF/dt  = F',   dF'/dt = w_F,   E[w_F(t) w_F(s)] = q_force_rate * delta(t - s)   (N^2/s^3)

Both y and P are *measured*: y with ``r_position`` (m) standard deviation (for a 1 um
quantiser the honest value is 0.29 um; a larger one makes the filter smoother and
slower), P from the two pressure sensors with ``r_pressure`` (Pa) each, i.e.
S sqrt(2) r_pressure on P. The system is linear time-invariant, so the filter uses the
steady-state gain of the discrete algebraic Riccati equation (Van Loan discretisation
of the process noise), computed once per sample period (a few are cached, for the rare
cycles whose dt differs by more than 5 %): a step is a 6-state correct/predict in plain
floats (a few microseconds; :func:`bench` measures it).

The acceleration returned is a = (P_hat - b_v v_hat - F_hat) / M from the filtered
states: it follows the (filtered) pneumatic force without a differentiator's lag; F_hat
is the slow part. ``est.force`` is F_hat (``est.force_rate`` its rate, ``est.pneumatic_force``
the filtered P), all at the last sample.

The parameters (M, b_v, S) are the controller's model (``plant`` with
``controller.model`` overrides), so mass/friction mismatch reaches the filter too.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from ..errors import DesignError
from .model import BenchParams, controller_model_section
from .params import section


def _van_loan(A, Qc, dt):
    """(Ad, Qd): exact discretisation of dx = A x dt + dw, E[dw dw'] = Qc dt (Van Loan 1978)."""
    n = A.shape[0]
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -A
    vl[:n, n:] = Qc
    vl[n:, n:] = A.T
    E = expm(vl * dt)
    Ad = E[n:, n:].T
    return Ad, Ad @ E[:n, n:]


_GAINS: dict = {}          # the filter's numbers and dt -> (Ad, K, P): a sweep's worker builds the same filter per run
GAINS_KEPT = 32


def _steady_state(Ad, C, Qd, R):
    """(P, K): a-priori steady-state covariance and correction gain, or DesignError."""
    try:
        P = solve_discrete_are(Ad.T, C.T, Qd, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"kalman estimator: no steady-state solution ({exc})") from None
    if not np.all(np.isfinite(P)):
        raise DesignError("kalman estimator: no finite steady-state covariance")
    return P, P @ C.T @ np.linalg.inv(C @ P @ C.T + R)


class KalmanEstimator:
    """Steady-state Kalman filter on (y, v, P, dP/dt, F, dF/dt), measuring y and P = S (p_P - p_N).

    ``controller.estimator: kalman``. P (the pneumatic force) and F (the external force)
    are integrated random walks: d2P/dt2 and d2F/dt2 are white with intensities
    ``q_pneumatic`` and ``q_force_rate`` (N^2/s^3). Measurement noise: ``r_position`` (m)
    on y, ``r_pressure`` (Pa) on each pressure sensor, so S sqrt(2) r_pressure on P.
    Returns the filtered y, v and a = (P - b_v v - F)/M.
    """

    name = "kalman"

    def __init__(self, cfg=None, *, mass=None, friction=None, area=None, period=None,
                 q_force_rate=None, q_pneumatic=None, r_position=None, r_pressure=None):
        """The parameters as numbers (keywords, all required: their defaults are the schema's,
        ``controller.kalman``). :meth:`from_params` is the form the controller uses; a whole
        validated configuration ``cfg`` is accepted for convenience (keywords given win over it)."""
        args = {"mass": mass, "friction": friction, "area": area, "period": period,
                "q_force_rate": q_force_rate, "q_pneumatic": q_pneumatic, "r_position": r_position,
                "r_pressure": r_pressure}
        if cfg is not None:
            args = _config_arguments(cfg) | {k: v for k, v in args.items() if v is not None}
        _check(args, positive=("mass", "area", "period", "q_force_rate", "q_pneumatic", "r_position",
                               "r_pressure"), nonneg=("friction",))
        self.M, self.bv, self.S = float(args["mass"]), float(args["friction"]), float(args["area"])
        self.period = float(args["period"])
        self.q_f, self.q_p = float(args["q_force_rate"]), float(args["q_pneumatic"])
        self.r_y, self.r_p = float(args["r_position"]), float(args["r_pressure"])
        self._cache: dict = {}
        self._use(self.period)
        self.x = [0.0] * 6
        self.force = 0.0
        self.pneumatic_force = 0.0   # P_hat, N (the corrected estimate at the last sample)
        self.force_rate = 0.0        # dF_hat/dt, N/s

    @classmethod
    def from_params(cls, bench, kalman, period: float) -> "KalmanEstimator":
        """The filter for the controller's model ``bench`` (:class:`~.model.BenchParams`: M,
        b_v, S), the noise intensities ``kalman`` (the ``controller.kalman`` section, read by
        attribute) and the sample period (s)."""
        return cls(**_arguments(bench, kalman, period))

    def _gains(self, dt):
        key = round(dt, 9)
        got = self._cache.get(key)
        if got is not None:
            return got
        # the same numbers give the same gains, bit for bit: solved once per process (the
        # covariance kept read-only, shared by the filters that ask for it)
        shared = (self.M, self.bv, self.S, self.q_p, self.q_f, self.r_y, self.r_p, key)
        got = _GAINS.get(shared)
        if got is None:
            got = _GAINS[shared] = self._solve_gains(dt)
            while len(_GAINS) > GAINS_KEPT:
                del _GAINS[next(iter(_GAINS))]
        if len(self._cache) < 8:
            self._cache[key] = got
        return got

    def _solve_gains(self, dt):
        """(Ad as rows, K as (position, P) pairs, the a-priori covariance P) for the step ``dt``."""
        M, bv, S = self.M, self.bv, self.S
        n = 6
        A = np.zeros((n, n))
        A[0, 1] = 1.0
        A[1, 1], A[1, 2], A[1, 4] = -bv / M, 1.0 / M, -1.0 / M
        A[2, 3] = 1.0
        A[4, 5] = 1.0
        Qc = np.zeros((n, n))
        Qc[3, 3], Qc[5, 5] = self.q_p, self.q_f
        Ad, Qd = _van_loan(A, Qc, dt)
        Qd = 0.5 * (Qd + Qd.T)
        C = np.zeros((2, n))
        C[0, 0] = 1.0
        C[1, 2] = 1.0
        R = np.diag([self.r_y ** 2, 2.0 * (S * self.r_p) ** 2])
        P, K = _steady_state(Ad, C, Qd, R)
        P.setflags(write=False)
        return [list(map(float, r)) for r in Ad], [(float(a), float(b)) for a, b in K], P

    def _use(self, dt):
        """Take the gains for ``dt`` into the scalars that :meth:`step` reads."""
        Ad, K, self.P_prior = self._gains(dt)
        a0, a1 = Ad[0], Ad[1]
        self._a00, self._a01, self._a02, self._a03, self._a04, self._a05 = a0
        self._a10, self._a11, self._a12, self._a13, self._a14, self._a15 = a1
        self._a23, self._a45 = Ad[2][3], Ad[4][5]
        self._k00, self._k01 = K[0]
        self._k10, self._k11 = K[1]
        self._k20, self._k21 = K[2]
        self._k30, self._k31 = K[3]
        self._k40, self._k41 = K[4]
        self._k50, self._k51 = K[5]
        self._dt_used = dt

    @property
    def x(self) -> list:
        """The state (y, v, P, dP/dt, F, dF/dt), a priori for the next sample (a copy)."""
        return [self._x0, self._x1, self._x2, self._x3, self._x4, self._x5]

    @x.setter
    def x(self, value) -> None:
        self._x0, self._x1, self._x2, self._x3, self._x4, self._x5 = (float(v) for v in value)

    @property
    def gain(self):
        """Steady-state correction gain, 6 rows (y, v, P, dP, F, dF) x (position, P) columns."""
        return tuple(self._gains(self.period)[1])

    def reset(self, m) -> None:
        """Start at the measured position, at rest, with F balancing the measured pneumatic force."""
        dp = m.p_P - m.p_N
        if not (math.isfinite(m.position) and math.isfinite(dp)):
            raise DesignError("kalman estimator needs finite position and pressures at arming")
        v = 0.0 if math.isnan(m.velocity) else m.velocity
        a0 = 0.0 if math.isnan(m.acceleration) else m.acceleration
        P = self.S * dp
        self.x = [m.position, v, P, 0.0, P - self.bv * v - self.M * a0, 0.0]
        self.force = self._x4
        self.pneumatic_force = P
        self.force_rate = 0.0
        self._use(self.period)

    def resync(self, m, hold_force: bool = False) -> None:
        """After a gap in the samples: restart from the measured position and pneumatic force
        with the velocity and the acceleration held (the external force moves with the
        pneumatic force, so the acceleration estimate does not jump; the filter corrects it
        from there). Its random-walk model cannot predict over a gap; the rates are dropped.

        ``hold_force`` (``controller.cascade.gap_force: hold``): the external force is held
        instead and the acceleration follows the measured P. Over a stall the valves hold their
        command, which moves P, not the load or the seals' friction: the change of P is a real
        acceleration of the piston (docs/control.md, "Round 6b: after a stall")."""
        P = self.S * (m.p_P - m.p_N)
        self._x0 = m.position
        if not hold_force:
            self._x4 += P - self._x2
        self._x2 = P
        self._x3 = 0.0
        self._x5 = 0.0

    def step(self, m, dt):
        """Correct with this sample (y, pressures), return (y, v, a) at t_k, predict to t_k + dt:
        :meth:`step_known` with no known force (F + 0.0 is F: the same numbers)."""
        return self.step_known(m, dt, 0.0)

    def step_known(self, m, dt, force_known):
        """:meth:`step` with a known part of the external force, ``force_known`` (N, held over
        the step: a measured load, docs/control.md "Round 6a"): it acts on the motion in the
        prediction as a constant F does (the columns of F in Ad), so the filter's force state
        F (``est.force``) estimates the rest only. The gains are :meth:`step`'s (a known input
        does not change the covariance). Returns (y, v, a) with a = (P - b_v v - F - force_known)/M."""
        if abs(dt - self._dt_used) > 0.05 * self._dt_used:
            self._use(dt if dt > 0.0 else self.period)
        e0 = m.position - self._x0
        e1 = self.S * (m.p_P - m.p_N) - self._x2
        y = self._x0 + self._k00 * e0 + self._k01 * e1
        v = self._x1 + self._k10 * e0 + self._k11 * e1
        P = self._x2 + self._k20 * e0 + self._k21 * e1
        dP = self._x3 + self._k30 * e0 + self._k31 * e1
        F = self._x4 + self._k40 * e0 + self._k41 * e1
        dF = self._x5 + self._k50 * e0 + self._k51 * e1
        Ft = F + force_known
        self._x0 = (self._a00 * y + self._a01 * v + self._a02 * P + self._a03 * dP + self._a04 * Ft
                    + self._a05 * dF)
        self._x1 = (self._a10 * y + self._a11 * v + self._a12 * P + self._a13 * dP + self._a14 * Ft
                    + self._a15 * dF)
        self._x2 = P + self._a23 * dP
        self._x3 = dP
        self._x4 = F + self._a45 * dF
        self._x5 = dF
        self.force = F
        self.pneumatic_force = P
        self.force_rate = dF
        return y, v, (P - self.bv * v - Ft) / self.M

    def take_known(self, force_known):
        """At arming: the force state becomes the rest, the whole force less ``force_known`` (N)."""
        self._x4 -= force_known
        self.force = self._x4


def _arguments(bench, kalman, period: float) -> dict:
    return {"mass": bench.mass, "friction": bench.friction, "area": bench.area, "period": period,
            "q_force_rate": kalman.q_force_rate, "q_pneumatic": kalman.q_pneumatic,
            "r_position": kalman.r_position, "r_pressure": kalman.r_pressure}


def _config_arguments(cfg) -> dict:
    """The constructor's numbers from a validated configuration (a mapping of its shape)."""
    bench = BenchParams.from_config(controller_model_section(cfg["plant"], cfg["controller"]["model"]))
    return _arguments(bench, section(cfg["controller"]).kalman, 1.0 / cfg["loop"]["rate_hz"])


def _check(vals, positive=(), nonneg=()):
    """The one check of the constructor's numbers (DesignError naming the parameter)."""
    for name, v in vals.items():
        if v is None:
            raise DesignError(f"kalman estimator: {name} is required")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DesignError(f"kalman estimator: {name} must be a finite number, got {v!r}")
    for name in positive:
        if not vals[name] > 0.0:
            raise DesignError(f"kalman estimator: {name} must be > 0, got {vals[name]!r}")
    for name in nonneg:
        if vals[name] < 0.0:
            raise DesignError(f"kalman estimator: {name} must be >= 0, got {vals[name]!r}")


def bench(est=None, n: int = 20000) -> float:
    """Mean cost of one :meth:`KalmanEstimator.step` in microseconds (this machine)."""
    from hal.base import Measurement

    if est is None:
        est = KalmanEstimator(mass=3.4, friction=50.0, area=0.0045, period=1e-3,
                              q_force_rate=1e6, q_pneumatic=1e5, r_position=1e-6, r_pressure=300.0)
    m = Measurement(0.0, 0, 0.0, 5.0e5, 5.0e5)
    est.reset(m)
    dt = est.period
    t0 = time.perf_counter()
    for k in range(n):
        m.position = 1e-6 * (k % 7)
        est.step(m, dt)
    return (time.perf_counter() - t0) / n * 1e6

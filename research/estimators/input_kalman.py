"""Study-only: the Kalman filter with the pressure difference as an input (docs/output_feedback.md).

It lost to :class:`epneu_rt.control.kalman.KalmanEstimator` (the pneumatic force as a
state); kept here, outside the installed package, so that the study can be re-run.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from epneu_rt.control.kalman import _check, _steady_state, _van_loan
from epneu_rt.control.model import controller_model_section
from epneu_rt.errors import DesignError


def _discretise(M, bv, S, dt, q_force_rate, r_pressure, force_states=1):
    """Exact ZOH discretisation (Ad, Bd) and process-noise covariance Qd (Van Loan).

    force_states 1: state (y, v, F), dF/dt = w. 2: state (y, v, F, dF/dt), d2F/dt2 = w.
    """
    n = 2 + force_states
    A = np.zeros((n, n))
    A[0, 1] = 1.0
    A[1, 1] = -bv / M
    A[1, 2] = -1.0 / M
    if force_states == 2:
        A[2, 3] = 1.0
    B = np.zeros((n, 1))
    B[1, 0] = S / M
    # (Ad, Bd) from the augmented exponential
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = expm(aug * dt)
    Ad, Bd = E[:n, :n], E[:n, n:]
    # force random walk: Van Loan
    Qc = np.zeros((n, n))
    Qc[n - 1, n - 1] = q_force_rate
    _, Qd = _van_loan(A, Qc, dt)
    # pressure noise: white per sample, held over the interval, two independent sensors
    Qd = Qd + (Bd @ Bd.T) * (2.0 * r_pressure ** 2)
    Qd = 0.5 * (Qd + Qd.T)
    return Ad, Bd, Qd


class InputKalman:
    """Kalman filter on (y, v, F[, dF/dt]) with the pressure difference as an *input* (studied, not the default).

    ``force_states``: 1 = the force is a random walk (``q_force_rate`` is the intensity of
    dF/dt, N^2/s); 2 = the force rate is a random walk (``q_force_rate`` is then the
    intensity of d2F/dt2, N^2/s^3), which removes the estimate's lag on a ramp-like force.
    """

    name = "kalman_input"

    def __init__(self, cfg: dict | None = None, *, mass=None, friction=None, area=None, period=None,
                 q_force_rate=None, r_position=None, r_pressure=None, pressure_tau: float = 0.0,
                 force_states: int = 1):
        if cfg is not None:
            plant = controller_model_section(cfg["plant"], cfg["controller"]["model"])
            k = cfg["controller"]["kalman"]
            mass = plant["mass"] if mass is None else mass
            friction = plant["friction"] if friction is None else friction
            area = plant["area"] if area is None else area
            period = 1.0 / cfg["loop"]["rate_hz"] if period is None else period
            q_force_rate = k["q_force_rate"] if q_force_rate is None else q_force_rate
            r_position = k["r_position"] if r_position is None else r_position
            r_pressure = k["r_pressure"] if r_pressure is None else r_pressure
            force_states = int(k.get("force_states", force_states))
            pressure_tau = float(k.get("pressure_tau", pressure_tau))
        vals = {"mass": mass, "friction": friction, "area": area, "period": period,
                "q_force_rate": q_force_rate, "r_position": r_position, "r_pressure": r_pressure,
                "pressure_tau": pressure_tau}
        for name, v in vals.items():
            if v is None:
                raise DesignError(f"kalman estimator: {name} is required")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise DesignError(f"kalman estimator: {name} must be a finite number, got {v!r}")
        for name in ("mass", "area", "period", "r_position", "r_pressure", "q_force_rate"):
            if not vals[name] > 0.0:
                raise DesignError(f"kalman estimator: {name} must be > 0, got {vals[name]!r}")
        for name in ("friction", "pressure_tau"):
            if vals[name] < 0.0:
                raise DesignError(f"kalman estimator: {name} must be >= 0, got {vals[name]!r}")
        if force_states not in (1, 2):
            raise DesignError(f"kalman estimator: force_states must be 1 or 2, got {force_states!r}")
        self.M, self.bv, self.S = float(mass), float(friction), float(area)
        self.period = float(period)
        self.q, self.r_y, self.r_p = float(q_force_rate), float(r_position), float(r_pressure)
        self.tau_p = float(pressure_tau)
        self.nf = int(force_states)
        self._cache: dict = {}
        self._use(self.period)
        self.x = [0.0] * (2 + self.nf)
        self.dp_f = 0.0
        self.force = 0.0

    # --- design ---------------------------------------------------------------
    def _gains(self, dt):
        key = round(dt, 9)
        got = self._cache.get(key)
        if got is not None:
            return got
        Ad, Bd, Qd = _discretise(self.M, self.bv, self.S, dt, self.q, self.r_p, self.nf)
        n = Ad.shape[0]
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        R = np.array([[self.r_y ** 2]])
        P, K = _steady_state(Ad, C, Qd, R)  # a-priori covariance, correction gain
        K = K.ravel()
        got = ([list(map(float, r)) for r in Ad], [float(b) for b in Bd.ravel()], [float(k) for k in K], P)
        if len(self._cache) < 8:
            self._cache[key] = got
        return got

    def _use(self, dt):
        self._Ad, self._Bd, self._K, self.P_prior = self._gains(dt)
        self._dt_used = dt

    @property
    def gain(self):
        """The steady-state correction gain (on y, v, F[, dF/dt]) at the nominal period."""
        return tuple(self._gains(self.period)[2])

    # --- interface --------------------------------------------------------------
    def reset(self, m) -> None:
        """Start at the measured position, at rest, with the force that balances the pressures."""
        dp = m.p_P - m.p_N
        if not (math.isfinite(m.position) and math.isfinite(dp)):
            raise DesignError("kalman estimator needs finite position and pressures at arming")
        v = 0.0 if math.isnan(m.velocity) else m.velocity
        a0 = 0.0 if math.isnan(m.acceleration) else m.acceleration
        self.x = [m.position, v, self.S * dp - self.bv * v - self.M * a0] + [0.0] * (self.nf - 1)
        self.dp_f = dp
        self.force = self.x[2]
        self._use(self.period)

    def step(self, m, dt):
        """Correct with this sample's position, return (y, v, a) at t_k, predict to t_k + dt."""
        if abs(dt - self._dt_used) > 0.05 * self._dt_used:
            self._use(dt if dt > 0.0 else self.period)
        K = self._K
        x = self.x
        e = m.position - x[0]
        xc = [xi + ki * e for xi, ki in zip(x, K)]
        dp = m.p_P - m.p_N
        if self.tau_p > 0.0:
            self.dp_f += (dp - self.dp_f) * (dt / (self.tau_p + dt))
            dpa = self.dp_f
        else:
            dpa = dp
        y, v, F = xc[0], xc[1], xc[2]
        a = (self.S * dpa - self.bv * v - F) / self.M
        Bd = self._Bd
        self.x = [sum(r * c for r, c in zip(row, xc)) + b * dp for row, b in zip(self._Ad, Bd)]
        self.force = F
        return y, v, a

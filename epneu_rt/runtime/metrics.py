"""Tracking and control figures of a run, computed the same way everywhere
(closed-loop simulation, runtime summary, report)."""
from __future__ import annotations

import math

import numpy as np


def tracking(t, sigma, tf: float) -> dict:
    """sigma: tracking error (true position where known). Values in metres."""
    t = np.asarray(t, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    if t.size == 0:
        return {"sigma_at_tf": None, "sigma_at_half_tf": None, "max_abs_sigma_after_tf": None,
                "rms_sigma_after_tf": None, "max_abs_sigma": None}

    def at(time):
        if time > t[-1] + 0.5 * _dt(t):
            return None
        return float(abs(sigma[int(np.argmin(np.abs(t - time)))]))

    after = t >= tf - 1e-9
    tail = sigma[after]
    return {
        "sigma_at_tf": at(tf),
        "sigma_at_half_tf": at(0.5 * tf),
        "max_abs_sigma_after_tf": float(np.max(np.abs(tail))) if tail.size else None,
        "rms_sigma_after_tf": float(np.sqrt(np.mean(tail ** 2))) if tail.size else None,
        "max_abs_sigma": float(np.nanmax(np.abs(sigma))),
    }


def control(u, u_max: float) -> dict:
    u = np.asarray(u, dtype=float)
    if u.size == 0:
        return {"max_abs_u": None, "total_variation_u": None, "saturated_fraction": None}
    return {
        "max_abs_u": float(np.max(np.abs(u))),
        "total_variation_u": float(np.sum(np.abs(np.diff(u)))),
        "saturated_fraction": float(np.mean(np.abs(u) >= u_max * (1 - 1e-12))),
    }


def _dt(t):
    return float(t[1] - t[0]) if len(t) > 1 else 0.0


def diverged(sigma, bound: float = 0.072) -> bool:
    s = np.asarray(sigma, dtype=float)
    return bool(np.any(~np.isfinite(s)) or np.any(np.abs(s) > 2 * bound))


def fmt(x, scale=1.0, digits=3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * scale:.{digits}g}"


class OnlineStats:
    """The figures of :func:`tracking` and :func:`control`, accumulated cycle by cycle
    in constant memory (for the daemon, whose runs may last hours)."""

    def __init__(self, tf: float, period: float, u_max: float):
        self.tf = tf
        self.k_tf = int(round(tf / period))
        self.k_half = int(round(0.5 * tf / period))
        self.t_after = tf - 1e-9
        self.u_max = u_max * (1 - 1e-12)
        self.n = 0
        self.sigma_at_tf = None
        self.sigma_at_half_tf = None
        self.sup_after = 0.0
        self.sq_after = 0.0
        self.n_after = 0
        self.sup_all = 0.0
        self.u_abs_max = 0.0
        self.tv = 0.0
        self.n_sat = 0
        self._u_prev = None
        # the perturbation actuator: F_ext - F_ext,ref over the cycles that have both
        self.n_load = 0
        self.load_sq = 0.0
        self.load_sup = 0.0
        self.load_ref_sup = 0.0

    def add(self, k, t, sigma, u):
        a = abs(sigma)
        if k == self.k_tf:
            self.sigma_at_tf = a
        if k == self.k_half:
            self.sigma_at_half_tf = a
        if a > self.sup_all or a != a:
            self.sup_all = a
        if t >= self.t_after:
            self.n_after += 1
            self.sq_after += sigma * sigma
            if a > self.sup_after or a != a:
                self.sup_after = a
        au = abs(u)
        if au > self.u_abs_max:
            self.u_abs_max = au
        if au >= self.u_max:
            self.n_sat += 1
        if self._u_prev is not None:
            self.tv += abs(u - self._u_prev)
        self._u_prev = u
        self.n += 1

    def add_load(self, f_ref, f):
        """One cycle's load reference and measured force (N); NaN in either: not counted."""
        if f_ref != f_ref or f != f:
            return
        e = f - f_ref
        self.n_load += 1
        self.load_sq += e * e
        if abs(e) > self.load_sup:
            self.load_sup = abs(e)
        if abs(f_ref) > self.load_ref_sup:
            self.load_ref_sup = abs(f_ref)

    def load(self) -> dict:
        """rms and max of F_ext - F_ext,ref (N) over the cycles with both, None without any."""
        if not self.n_load:
            return {"rms_error": None, "max_abs_error": None, "max_abs_ref": None, "cycles": 0}
        return {"rms_error": math.sqrt(self.load_sq / self.n_load), "max_abs_error": self.load_sup,
                "max_abs_ref": self.load_ref_sup, "cycles": self.n_load}

    def tracking(self) -> dict:
        after = self.n_after > 0
        return {"sigma_at_tf": self.sigma_at_tf, "sigma_at_half_tf": self.sigma_at_half_tf,
                "max_abs_sigma_after_tf": self.sup_after if after else None,
                "rms_sigma_after_tf": math.sqrt(self.sq_after / self.n_after) if after else None,
                "max_abs_sigma": self.sup_all if self.n else None}

    def control(self) -> dict:
        if not self.n:
            return {"max_abs_u": None, "total_variation_u": None, "saturated_fraction": None}
        return {"max_abs_u": self.u_abs_max, "total_variation_u": self.tv,
                "saturated_fraction": self.n_sat / self.n}


HIST_BINS = 20000  # 1 us bins up to 20 ms; beyond goes into the last bin (max is kept exactly)


class Histogram:
    """Fixed-size latency histogram in microseconds: no allocation per sample."""

    __slots__ = ("bins", "n", "max", "total")

    def __init__(self):
        self.bins = [0] * HIST_BINS
        self.n = 0
        self.max = 0.0
        self.total = 0.0

    def add(self, us):
        i = int(us)
        if i < 0:
            i = 0
        elif i >= HIST_BINS:
            i = HIST_BINS - 1
        self.bins[i] += 1
        self.n += 1
        self.total += us
        if us > self.max:
            self.max = us

    def percentile(self, q: float) -> float | None:
        if self.n == 0:
            return None
        target = q / 100.0 * self.n
        acc = 0
        for i, c in enumerate(self.bins):
            acc += c
            if acc >= target and c:
                return min(i + 0.5, self.max)
        return self.max

    def summary(self) -> dict:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "p999": self.percentile(99.9),
                "max": self.max if self.n else None, "mean": self.total / self.n if self.n else None}

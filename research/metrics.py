"""Metrics of a run's signals for issue 24's target table (research/control-targets).

Pure functions of numpy arrays (a uniformly sampled signal and its period), tested on
synthetic signals with known answers in research/tests/test_metrics.py.
"""
from __future__ import annotations

import math

import numpy as np


def total_variation(u) -> float:
    """sum |u_k - u_{k-1}| (V for a command in V)."""
    u = np.asarray(u, dtype=float)
    return float(np.abs(np.diff(u)).sum()) if u.size > 1 else 0.0


def rms_above(u, dt: float, f_cut: float) -> float:
    """RMS of the part of u above f_cut (Hz): the FFT's bins above f_cut, by Parseval (the mean
    and everything at or below f_cut removed; one-sided spectrum of a real signal)."""
    u = np.asarray(u, dtype=float)
    n = u.size
    if n < 2:
        return 0.0
    U = np.fft.rfft(u)
    f = np.fft.rfftfreq(n, dt)
    w = np.full(f.shape, 2.0)      # one-sided: every bin but DC and Nyquist counts twice
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    keep = f > f_cut
    return float(math.sqrt((w[keep] * np.abs(U[keep]) ** 2).sum()) / n)


def tone(u, dt: float, f_min: float = 5.0) -> tuple[float, float]:
    """(frequency Hz, amplitude) of the largest spectral line of u above f_min. The frequency:
    the peak bin of the Hann-windowed spectrum, refined by the parabola through the log
    magnitudes of it and its neighbours; the amplitude: the least-squares fit of
    a cos + b sin + c at that frequency over the whole record."""
    u = np.asarray(u, dtype=float)
    n = u.size
    w = np.hanning(n)
    U = np.abs(np.fft.rfft((u - u.mean()) * w))
    f = np.fft.rfftfreq(n, dt)
    idx = np.nonzero(f > f_min)[0]
    k = int(idx[np.argmax(U[idx])])
    p = 0.0
    if 0 < k < len(U) - 1 and min(U[k - 1], U[k], U[k + 1]) > 0:
        a, b, c = np.log(U[k - 1]), np.log(U[k]), np.log(U[k + 1])
        den = a - 2 * b + c
        p = 0.5 * (a - c) / den if den != 0 else 0.0
    freq = (k + p) / (n * dt)
    t = np.arange(n) * dt
    X = np.column_stack([np.cos(2 * math.pi * freq * t), np.sin(2 * math.pi * freq * t), np.ones(n)])
    coef = np.linalg.lstsq(X, u, rcond=None)[0]
    return float(freq), float(math.hypot(coef[0], coef[1]))


def peak_abs(x, t, t0: float = -math.inf, t1: float = math.inf) -> float:
    """max |x| over t0 <= t <= t1 (NaN if no sample there)."""
    x, t = np.asarray(x, dtype=float), np.asarray(t, dtype=float)
    sel = (t >= t0) & (t <= t1)
    return float(np.abs(x[sel]).max()) if sel.any() else math.nan


def band_rms(u, dt: float, f_lo: float, f_hi: float) -> float:
    """RMS of the part of u in f_lo < f <= f_hi (Hz), by Parseval on the FFT (one-sided). A cycle
    whose frequency wanders spreads over many bins; sqrt(2) times this is its amplitude as one sine."""
    u = np.asarray(u, dtype=float)
    n = u.size
    if n < 2:
        return 0.0
    U = np.fft.rfft(u)
    f = np.fft.rfftfreq(n, dt)
    w = np.full(f.shape, 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    keep = (f > f_lo) & (f <= f_hi)
    return float(math.sqrt((w[keep] * np.abs(U[keep]) ** 2).sum()) / n)

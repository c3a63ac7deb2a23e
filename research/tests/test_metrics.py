"""The target table's metrics on synthetic signals with known answers."""
import sys
from pathlib import Path

# research/ is not a package: its modules are imported from the folder (no conftest.py here:
# tests/ imports its own `conftest` by name)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import math

import numpy as np
import pytest

import metrics

DT = 1e-3


def _t(seconds):
    return np.arange(int(round(seconds / DT))) * DT


def test_total_variation_of_a_square_wave_is_twice_the_amplitude_per_edge():
    t = _t(1.0)
    u = np.where(np.sin(2 * math.pi * 5 * t + 0.1) >= 0, 0.7, -0.7)   # 10 edges in 1 s
    assert metrics.total_variation(u) == pytest.approx(10 * 1.4, abs=1e-12)


def test_total_variation_of_a_sampled_sine_is_four_amplitudes_per_period():
    t = _t(1.0)
    u = 0.5 * np.sin(2 * math.pi * 10 * t)       # samples hit the peaks exactly (25 per quarter)
    # 10 periods of 4 amplitudes, less the last sample's step back to 0 (t = 1 s not sampled)
    missing = 0.5 * abs(math.sin(2 * math.pi * 10 * 0.999))
    assert metrics.total_variation(u) == pytest.approx(10 * 4 * 0.5 - missing, rel=1e-9)


def test_rms_above_keeps_only_the_lines_above_the_cut():
    t = _t(2.0)
    u = 1.0 + 0.5 * np.sin(2 * math.pi * 3 * t) + 0.2 * np.sin(2 * math.pi * 37 * t) + 0.1 * np.cos(2 * math.pi * 74 * t)
    assert metrics.rms_above(u, DT, 10.0) == pytest.approx(math.sqrt(0.2 ** 2 / 2 + 0.1 ** 2 / 2), rel=1e-9)
    assert metrics.rms_above(u, DT, 50.0) == pytest.approx(0.1 / math.sqrt(2), rel=1e-9)
    assert metrics.rms_above(u, DT, 1.0) == pytest.approx(math.sqrt(0.125 + 0.02 + 0.005), rel=1e-9)


def test_rms_above_of_white_noise_is_its_share_of_the_band():
    rng = np.random.default_rng(1)
    u = rng.normal(0.0, 1.0, 200000)
    # flat spectrum up to 500 Hz: above 100 Hz is 80 % of the power
    assert metrics.rms_above(u, DT, 100.0) == pytest.approx(math.sqrt(0.8), rel=0.01)


@pytest.mark.parametrize("f, a", [(37.0, 0.72), (37.3, 0.72), (52.85, 0.18)])
def test_tone_finds_the_line_between_bins(f, a):
    t = _t(8.0)
    u = 0.3 * np.sin(2 * math.pi * 0.16 * t) + a * np.sin(2 * math.pi * f * t + 0.4) + 0.3 * a * np.sin(4 * math.pi * f * t)
    got_f, got_a = metrics.tone(u, DT, 5.0)
    assert got_f == pytest.approx(f, abs=0.02)
    assert got_a == pytest.approx(a, rel=0.02)


def test_peak_abs_over_a_window():
    t = _t(10.0)
    x = np.where(t < 4.0, 0.001, 0.0) + np.where((t >= 4.0) & (t < 4.2), -0.003, 0.0) + np.where(t >= 5.0, 0.0004, 0.0)
    assert metrics.peak_abs(x, t, 4.0) == pytest.approx(0.003)
    assert metrics.peak_abs(x, t, 4.5) == pytest.approx(0.0004)
    assert math.isnan(metrics.peak_abs(x, t, 20.0))


def test_band_rms_of_a_wandering_tone_holds_its_power():
    # a 37 Hz tone whose frequency wanders by +-3 Hz: one line holds little of it, the band all
    t = _t(8.0)
    phase = 2 * math.pi * 37 * t + (3.0 / 0.7) * np.sin(2 * math.pi * 0.7 * t)
    u = 1.5 * np.sin(phase) + 0.2 * np.sin(2 * math.pi * 0.16 * t)
    assert metrics.band_rms(u, DT, 20.0, 60.0) * math.sqrt(2) == pytest.approx(1.5, rel=0.01)
    assert metrics.tone(u, DT, 5.0)[1] < 0.8 * 1.5

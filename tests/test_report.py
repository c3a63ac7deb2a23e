"""epneu-report on real MCAP logs (normal and cut short)."""
from __future__ import annotations

import json
import math
import os

import pytest

from epneu_rt.record.fields import FIELD_INDEX, FIELD_NAMES, FLAG_AFTER_TF
from epneu_rt.record import Recorder, read_cycles
from epneu_rt.report import main

N = len(FIELD_NAMES)
FIGS = ("position.png", "control_pressure.png", "sigma_log.png")


def cycle_row(i: int, dt: float = 1e-3) -> tuple:
    t = i * dt
    r = [0.0] * N
    y_ref = 0.04 * math.sin(t)
    sigma = 0.01 * math.exp(-3 * t) + 1e-6 * math.sin(50 * t)
    r[FIELD_INDEX["t"]] = t
    r[FIELD_INDEX["seq"]] = i
    r[FIELD_INDEX["y"]] = y_ref + sigma
    r[FIELD_INDEX["y_true"]] = y_ref + sigma * 1.01
    r[FIELD_INDEX["y_ref"]] = y_ref
    r[FIELD_INDEX["sigma"]] = sigma
    r[FIELD_INDEX["p_N"]] = 3.5e5 + 1e4 * math.sin(t)
    r[FIELD_INDEX["p_P"]] = 3.5e5 - 1e4 * math.sin(t)
    r[FIELD_INDEX["u"]] = 2.0 * math.sin(3 * t)
    r[FIELD_INDEX["u_P"]] = 2.0 * math.sin(3 * t)
    r[FIELD_INDEX["u_N"]] = -2.0 * math.sin(3 * t)
    r[FIELD_INDEX["flags"]] = FLAG_AFTER_TF if t > 2.0 else 0
    return tuple(r)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("rep") / "run.mcap"
    rec = Recorder(str(path), metadata={"design": {"tf": 2.0}, "config": {"controller": {"tf": 2.0}}})
    rec.start()
    for i in range(4000):
        rec.record(cycle_row(i))
    rec.record_fault(3.5, "stale", {"cycles": 6})
    rec.close()
    return path


def _check_out(out, capsys):
    for f in FIGS:
        p = out / f
        assert p.exists() and p.stat().st_size > 1000, f
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return json.loads((out / "summary.json").read_text())


def test_report_normal_log(log_path, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(log_path), "--out", str(out)]) == 0
    s = _check_out(out, capsys)
    text = capsys.readouterr().out
    assert "4000 cycles" in text and "truncated: no" in text and "stale" in text
    assert s["cycles"] == 4000 and s["truncated"] is False
    assert s["duration_s"] == pytest.approx(3.999)
    assert s["tf"] == 2.0 and s["tf_source"] == "design"
    assert s["max_abs_u"] == pytest.approx(2.0, rel=1e-3)
    assert s["total_variation_u"] > 7.0
    # tracking error as in epneu-run's summary: y_true - y_ref (= 1.01 sigma here)
    assert s["tracking_error_source"].startswith("y_true - y_ref")
    # y_true and y_ref are float32 in the log: each within 1.9e-9 m of the loop's (|y| < 0.0625 m)
    assert s["sigma_at_tf"] == pytest.approx(1.01 * abs(cycle_row(2000)[FIELD_INDEX["sigma"]]), abs=4e-9)
    assert s["max_abs_sigma_after_tf"] < 1.01 * (0.01 * math.exp(-6) + 1e-6) + 1e-12
    assert s["saturated_fraction"] == 0.0
    assert [f["kind"] for f in s["faults"]] == ["stale"]
    assert s["flag_counts"]["after_tf"] == 1999


def test_report_default_out_dir(log_path, capsys):
    assert main([str(log_path)]) == 0
    _check_out(log_path.parent / "run_report", capsys)


def test_report_truncated_log(log_path, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = log_path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])          # as if the writer was killed
    log = read_cycles(cut)
    assert log.truncated and 0 < len(log) < 4000
    out = tmp_path / "cut_out"
    assert main([str(cut), "--out", str(out)]) == 0
    s = _check_out(out, capsys)
    assert s["truncated"] is True and s["cycles"] == len(log)
    assert "truncated: yes" in capsys.readouterr().out


def test_report_missing_or_unreadable(tmp_path, capsys):
    assert main([str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing.mcap" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 50)
    assert main([str(junk)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "junk.mcap" in err
    assert not os.path.exists(tmp_path / "junk_report")


def test_report_reads_a_json_log_of_the_previous_code(tmp_path, capsys):
    """The JSON log written by the code before the binary encoding (tests/data)."""
    from epneu_rt.runtime import metrics

    path = os.path.join(os.path.dirname(__file__), "data", "json-log-v1.mcap")
    out = tmp_path / "old"
    assert main([path, "--out", str(out)]) == 0
    s = _check_out(out, capsys)
    log = read_cycles(path)
    assert s["cycles"] == 600 and [f["kind"] for f in s["faults"]] == ["position_jump"]
    c = metrics.control(log.column("u"), 10.0)
    assert s["max_abs_u"] == c["max_abs_u"] and s["total_variation_u"] == pytest.approx(c["total_variation_u"], rel=1e-12)


def _batches(data, rng):
    i = 0
    while i < len(data):
        k = int(rng.integers(1, 5000))
        yield data[i:i + k]
        i += k


@pytest.mark.parametrize("nan_in_tail", [False, True])
def test_streamed_figures_equal_metrics_on_the_whole_arrays(nan_in_tail):
    """Analysis, fed in batches of random sizes, gives metrics.tracking/control's numbers."""
    import numpy as np

    from epneu_rt.report import Analysis
    from epneu_rt.runtime import metrics

    rng = np.random.default_rng(7)
    n = 50_000
    t = np.arange(n) * 1e-3
    cols = {"t": t, "y": 0.04 * np.sin(t) + 1e-4 * rng.standard_normal(n), "y_ref": 0.04 * np.sin(t),
            "y_true": 0.04 * np.sin(t) + 1e-4 * rng.standard_normal(n), "sigma": 1e-3 * rng.standard_normal(n),
            "u": np.clip(12 * rng.standard_normal(n), -10, 10), "u_P": rng.standard_normal(n),
            "p_N": 5e5 + rng.standard_normal(n), "flags": rng.integers(0, 32, n).astype(float)}
    cols["y_true"][100:200] = np.nan                     # y where y_true is unknown
    if nan_in_tail:
        cols["y"][30_000] = np.nan
        cols["y_true"][30_000] = np.nan
        cols["u"][40_000] = np.nan
    a = Analysis(tuple(cols), {"design": {"tf": 2.0}, "config": {"limits": {"u_max": 10.0}}})
    data = np.column_stack([cols[c] for c in a.columns])
    for b in _batches(data, rng):
        a.add(b)
    s = a.summary()
    e = np.where(np.isfinite(cols["y_true"]), cols["y_true"], cols["y"]) - cols["y_ref"]
    tr = metrics.tracking(t, e, 2.0)
    c = metrics.control(cols["u"], 10.0)

    def same(x, y):
        if y is None or not np.isfinite(y):
            return x is None
        return x == pytest.approx(y, rel=1e-12, abs=0)

    for k in ("sigma_at_tf", "sigma_at_half_tf", "max_abs_sigma_after_tf", "rms_sigma_after_tf", "max_abs_sigma"):
        assert same(s[k], tr[k]), (k, s[k], tr[k])
    for k in ("max_abs_u", "total_variation_u", "saturated_fraction"):
        assert same(s[k], c[k]), (k, s[k], c[k])
    assert s["cycles"] == n and s["t_end"] == t[-1]
    flags = cols["flags"].astype(np.int64)
    assert s["flag_counts"]["after_tf"] == int(np.count_nonzero(flags & FLAG_AFTER_TF))


def test_envelope_keeps_every_sample_or_every_peak_in_bounded_points():
    import numpy as np

    from epneu_rt.report import Envelope

    rng = np.random.default_rng(3)
    # short: every sample, as it came
    t = np.arange(5000) * 1e-3
    v = rng.standard_normal(5000)
    e = Envelope(20000)
    for b in _batches(np.column_stack([t, v]), rng):
        e.add(b[:, 0], b[:, 1])
    et, ev = e.points()
    assert np.array_equal(et, t) and np.array_equal(ev, v)
    # long: at most max_points, each an actual sample, the extremes and a lone spike kept
    n = 1_000_003
    t = np.arange(n) * 1e-3
    v = np.sin(t) + 1e-3 * rng.standard_normal(n)
    v[777_777] = 50.0
    v[123_456] = -50.0
    v[500_000:500_100] = np.nan
    e = Envelope(20000)
    for b in _batches(np.column_stack([t, v]), rng):
        e.add(b[:, 0], b[:, 1])
    et, ev = e.points()
    assert 5000 <= len(et) <= 20000
    fin = np.isfinite(ev)
    idx = np.rint(et * 1e3).astype(int)
    assert np.array_equal(v[idx[fin]], ev[fin])            # real samples at their own times
    assert np.all(np.diff(et) >= 0)
    assert ev[fin].max() == 50.0 and et[np.nanargmax(ev)] == t[777_777]
    assert ev[fin].min() == -50.0 and et[np.nanargmin(ev)] == t[123_456]
    # every stretch of the log is represented: no gap wider than a few buckets
    assert np.max(np.diff(et)) < 4 * (t[-1] / 5000)

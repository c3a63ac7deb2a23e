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
    assert s["sigma_at_tf"] == pytest.approx(1.01 * abs(cycle_row(2000)[FIELD_INDEX["sigma"]]), rel=1e-6)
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

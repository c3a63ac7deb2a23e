"""The divergence watchdog goes safe long before the stroke limit; arming checks the whole run.

Every run is epneu-run's main (`epneu-run --fast`) on the sim backend, in this process
(conftest's ``epneu_run_here``; the console script adds nothing these tests look at).
"""
import json

import pytest

from epneu_rt import arming, config
from epneu_rt.record.fields import FLAG_FAULTED
from epneu_rt.record import read_cycles


@pytest.fixture
def _run(epneu_run_here):
    return lambda tmp_path, *sets, record=False: _run_here(epneu_run_here, tmp_path, *sets, record=record)


def _run_here(epneu_run_here, tmp_path, *sets, record=False):
    summ = tmp_path / "s.json"
    args = ["--config", "configs/ideal.yaml", "--fast", "--summary", str(summ), "--quiet"]
    args += ["--output", str(tmp_path / "r.mcap")] if record else ["--no-record"]
    for s in sets:
        args += ["--set", s]
    r = epneu_run_here(*args)
    return r, (json.loads(summ.read_text()) if summ.exists() else None)


def test_default_cases_never_trip_the_watchdog(_run, tmp_path):
    # the paper's scenario (ideal plant) and the slowest constant case: errors of ~0.1 mm stay far inside
    for sets in ([], ["controller.tf=5", "reference={kind: constant, value: 0.04}"]):
        r, s = _run(tmp_path, *sets)
        assert r.returncode == 0 and s["faults"] == [], (sets, r.stderr)


@pytest.mark.parametrize("gain", ["controller.differentiator.L=3", "controller.psi_form=printed"])
def test_a_destabilising_gain_goes_safe_well_before_the_stroke_limit(_run, tmp_path, gain):
    """Both diverge into a growing oscillation (docs/output_feedback.md); without the watchdog
    they ran to safety.stroke_limit (70 mm) 0.7-1.7 s in."""
    r, s = _run(tmp_path, gain, record=True)
    assert r.returncode == 3, r.stderr
    first = s["faults"][0]
    assert first["kind"] == "tracking_divergence", s["faults"]
    log = read_cycles(str(tmp_path / "r.mcap"))
    y_true = log.column("y_true")
    k = int(round(first["t"] * 1000))
    assert abs(y_true[: k + 1]).max() < 0.060        # the piston never came near the 70 mm limit
    faulted = (log.column("flags").astype(int) & FLAG_FAULTED) != 0
    assert faulted[k] and faulted[k:].all()
    assert (log.column("u_P")[k:] == 0.0).all() and (log.column("u_N")[k:] == 0.0).all()
    assert not any(f["kind"] == "stroke_limit" for f in s["faults"])


def test_horizon_covers_the_run_or_one_period_after_tf():
    cfg = config.build({"loop": {"duration": 30.0}})
    assert arming.horizon(cfg, 2.0) == pytest.approx(2.0 + 2 * 3.141592653589793)
    assert arming.horizon(config.build({"loop": {"duration": 3.0}}), 2.0) == 3.0
    assert arming.horizon(config.build({"loop": {"duration": 0.0}}), 2.0) == pytest.approx(2.0 + 6.283185307)
    const = config.build({"reference": {"kind": "constant", "value": 0.01}, "loop": {"duration": 0.0}})
    assert arming.horizon(const, 4.0) == 4.5
    step = config.build({"reference": {"kind": "smooth_step", "start": 1.0, "duration": 5.0}})
    assert arming.horizon(step, 2.0) == 6.5


def test_a_reference_beyond_the_stroke_is_refused_at_arming(_run, tmp_path):
    # before: armed (the prediction covered tF + 0.5 s), then faulted at t = 3.9 s
    r, s = _run(tmp_path, "reference.amplitude=0.1", "controller.tf=3")
    assert r.returncode == 2 and s is None
    line = r.stderr.strip().splitlines()[-1]
    assert "|y_ref| = 100.0 mm" in line and "stroke" in line


def test_a_reference_too_fast_is_refused_at_arming(_run, tmp_path):
    r, _ = _run(tmp_path, "reference.omega=30")      # 0.04 m * 30 rad/s = 1.2 m/s > v_max
    assert r.returncode == 2 and "safety.v_max" in r.stderr


def test_the_prediction_runs_over_the_horizon(_run, tmp_path):
    r, s = _run(tmp_path, "loop.duration=4")
    assert r.returncode == 0 and s["arming"]["horizon_s"] == 4.0
    r, s = _run(tmp_path)
    assert s["arming"]["horizon_s"] == pytest.approx(2.0 + 6.283185307)

"""The controller on the bench twin (issue 12 item 2): the 8 cases as `epneu-run --fast
--no-record` runs them, in this process through the session (epneu_rt.session.run_experiment,
what the console script calls; tests/test_session.py holds its summary equal to the file the
console script writes), with

* configs/sim.yaml, the main job: the twin with its load actuator and the loaded force cascade
  (docs/bench_twin.md, "The main job"), which meets the issue's target (|sigma(tF)| <= 0.5 mm
  and sup after tF <= 0.5 mm in all 8, no fault, |u| <= 10 V);
* configs/twin.yaml with the former tuned setting (research/notes/twin-attempts.md, "After", "Tuned"): the
  calibrated compensation, the Kalman estimator with q_pneumatic 1e7, observer gains
  k1 = k2 = 200, tracking gain Q = diag(1e7, 1e5, 1e4): no fault, up to 1.61 mm.

Simulated time and seeded noise: the figures are the same on any machine."""
import os

import pytest

from conftest import ROOT
from epneu_rt import session

REFS = {"sine": "{kind: sine, amplitude: 0.04, omega: 1.0}", "constant": "{kind: constant, value: 0.04}"}
TFS = (2.0, 3.0, 4.0, 5.0)
COMPENSATION = ("{valve_offset: 0.03, valve_dead_zone: 0.02, coulomb_friction: 60.0, "
                "static_friction: 90.0, stribeck_velocity: 0.01}")
BEST = ["controller.observer.k1=200", "controller.observer.k2=200", "controller.estimator=kalman",
        "controller.kalman.q_pneumatic=1.0e7", "controller.tracking_q=[1.0e7, 1.0e5, 1.0e4]",
        f"controller.compensation={COMPENSATION}"]


def _run(ref, tf, sets, configs=("configs/twin.yaml",)):
    """``epneu-run --config C... --fast --no-record --set controller.tf=TF --set reference=REF
    --set S...``, in process: the summary's figures."""
    opts = session.command_line_sets(fast=True, no_record=True)
    src = session.ConfigSource(tuple(os.path.join(ROOT, c) for c in configs),
                               (*opts, f"controller.tf={tf!r}", f"reference={REFS[ref]}", *sets))
    summary = session.run_experiment(src.load())
    assert summary.exit_code() in (0, 3), summary.problem()   # 3: the run ended faulted (safe state held)
    s = summary.to_json()
    return {"ref": ref, "tf": tf, "sigma_at_tf": s["tracking"]["sigma_at_tf"],
            "sup": s["tracking"]["max_abs_sigma_after_tf"], "faults": [f["kind"] for f in s["faults"]],
            "max_abs_u": s["control"]["max_abs_u"], "tv_u": s["control"]["total_variation_u"]}


def _table(sets, cases, configs=("configs/twin.yaml",)):
    return [_run(ref, tf, sets, configs) for ref, tf in cases]


EIGHT = [(r, tf) for r in REFS for tf in TFS]


@pytest.fixture(scope="module")
def twin_best():
    return _table(BEST, EIGHT)


def test_twin_8_cases_run_to_the_end_without_a_fault(twin_best):
    """With the compensation and the tuned gains the 8 runs stay in the envelope (today's
    controller: 8 of 8 stopped by the divergence watchdog)."""
    assert len(twin_best) == 8
    for r in twin_best:
        assert r["faults"] == [], r
        assert r["max_abs_u"] <= 10.0
        assert r["sigma_at_tf"] is not None and r["sup"] is not None
        assert r["sup"] < 0.004, r          # measured: <= 1.61 mm


@pytest.fixture(scope="module")
def twin_main():
    return _table([], EIGHT, configs=("configs/sim.yaml",))


def test_main_job_meets_the_issues_target_in_the_8_cases(twin_main, twin_best):
    """configs/sim.yaml's 8 cases: the twin with its load actuator and the force cascade
    (docs/bench_twin.md, "The main job", gives the measured table: sup after tF 0.431-0.480 mm
    sine, 0.369-0.417 mm constant, max |u| 1.83-6.58 V, TV(u) 1586-1862 / 443-545 V; setting G
    on the same load model misses 0.5 mm in 3 of 8, worst 0.589 mm; the former tuned setting's
    TV(u) is 570-2170 V). 0.5 mm is issue 12's target itself; TV(u) and |u| bounded for
    regressions, within 5 % of the measured worst."""
    assert len(twin_main) == 8
    for r in twin_main:
        assert r["faults"] == [], r
        assert r["max_abs_u"] <= 7.0, r
        assert abs(r["sigma_at_tf"]) <= 5e-4 and r["sup"] <= 5e-4, r
        assert r["tv_u"] <= (1950.0 if r["ref"] == "sine" else 575.0), r
    # and well under half the former tuned setting's worst case
    assert max(r["sup"] for r in twin_main) < 0.5 * max(r["sup"] for r in twin_best)
    print("\nthe main job (configs/sim.yaml): ref tF |sigma(tF)| mm, sup after tF mm, max|u| V, TV(u) V")
    for r in twin_main:
        print(f"  {r['ref']:8s} {r['tf']:g}  {abs(r['sigma_at_tf']) * 1e3:.3f}  {r['sup'] * 1e3:.3f}  "
              f"{r['max_abs_u']:.2f}  {r['tv_u']:.0f}")


def test_todays_controller_faults_on_the_twin():
    """The 'before' row, two of the 8 cases: no compensation, default gains."""
    rows = _table([], [("sine", 2.0), ("constant", 5.0)])
    assert all(r["faults"] for r in rows), rows


def test_valve_compensation_cancels_the_twin_valves_dead_band_and_offset():
    """The twin's dead band (20 mV) and null offset (30 mV) alone, today's controller: without
    compensation the sine case misses the target (measured 1.23 mm), with the calibrated
    valve_offset and valve_dead_zone both cases meet it (measured <= 0.16 mm)."""
    plant = ["plant.coulomb_friction=0.0", "plant.static_friction=0.0", "plant.valve.bandwidth_hz=0.0",
             "sim.delay_cycles={command: 0, measurement: 0}"]
    comp = ["controller.compensation={valve_offset: 0.03, valve_dead_zone: 0.02}"]
    cases = [("sine", 2.0), ("constant", 2.0)]
    off = _table(plant, cases)
    on = _table(plant + comp, cases)
    for r in on:
        assert r["faults"] == [] and abs(r["sigma_at_tf"]) <= 5e-4 and r["sup"] <= 5e-4, r
    assert off[0]["faults"] == [] and off[0]["sup"] > 5e-4, off


def test_the_hil_overlay_is_the_twin_and_the_main_jobs_controller(tmp_path):
    """configs/twin-overlay.yaml (what scripts/hil-vcan merges over bench.yaml for the emulator
    and the daemon) with the controller section of configs/sim.yaml (scripts/hil/controller_of.py,
    the daemon's) carry exactly the main job's plant, sensors, link and controller, except the
    load actuator: the overlay's is the exact `ideal` one (the HIL commands the load through it,
    HIL_LOAD=1; docs/load_actuator.md), the main job's the vendor-PID cylinder. The HIL's single
    case with them on the sim backend meets the HIL's twin bounds (issue 12's 0.5 mm at tF and
    after; measured 0.046 / 0.372 mm with the force cascade, G's was 0.012 / 0.377 mm)."""
    import yaml

    from epneu_rt import config

    main = config.as_dict(config.load("configs/sim.yaml"))
    ctl = tmp_path / "controller.yaml"
    ctl.write_text(yaml.safe_dump({"controller": main["controller"]}))
    hil = config.as_dict(config.load(["configs/bench.yaml", "configs/twin-overlay.yaml", str(ctl)]))
    for section in ("plant", "sensors"):
        want = dict(main[section])
        got = dict(hil[section])
        if section == "plant":
            assert got.pop("load_actuator")["kind"] == "ideal" and want.pop("load_actuator")["kind"] == "pid_cylinder"
        assert got == want, section
    assert hil["sim"]["delay_cycles"] == main["sim"]["delay_cycles"]
    assert hil["controller"] == main["controller"]
    files = (os.path.join(ROOT, "configs/twin.yaml"), os.path.join(ROOT, "configs/twin-overlay.yaml"), str(ctl))
    summary = session.run_experiment(session.ConfigSource(files, session.command_line_sets(
        duration=4.0, fast=True, no_record=True)).load())
    assert summary.exit_code() == 0, summary.problem()
    s = summary.to_json()
    assert s["faults"] == []
    assert abs(s["tracking"]["sigma_at_tf"]) <= 0.5e-3 and s["tracking"]["max_abs_sigma_after_tf"] <= 0.5e-3

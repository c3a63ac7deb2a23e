"""The force cascade after a stall (issue 24 round 6b; docs/control.md, "Round 6b: after a
stall"): ``controller.cascade.gap_force: hold`` keeps the Kalman's force estimate across the
gap, so the change of the pneumatic force that the held command made shows as the real
acceleration it is, instead of being booked to the load.

The stall is injected in simulated time (`sim.faults` kind stall in fast mode: the loop's clock
skips those cycles, the valves hold the last command), so nothing here depends on this
machine's speed; the runs go through the session as `epneu-run --fast` runs them.
"""
import os

import pytest

from conftest import ROOT
from epneu_rt import config, session
from epneu_rt.control.controller import build_controller
from epneu_rt.control.kalman import KalmanEstimator
from hal.base import Measurement

S = 0.0045


def _kalman():
    return KalmanEstimator(mass=4.0, friction=50.0, area=S, period=1e-3, q_force_rate=1.279276e8,
                           q_pneumatic=2.524429e8, r_position=1.344176e-06, r_pressure=300.0)


def _settled(est):
    """A filter settled on a piston at rest at 1 mm with 400 N of pneumatic force."""
    m = Measurement(0.0, 0, 1e-3, 5.0e5 + 400.0 / S / 2, 5.0e5 - 400.0 / S / 2)
    est.reset(m)
    for k in range(200):
        m.seq = k
        est.step(m, 1e-3)
    return est


@pytest.mark.parametrize("hold", [False, True])
def test_resync_moves_or_holds_the_force_estimate(hold):
    """After a gap the held command moved P by -80 N. ``shift`` (today's) moves F_hat with it
    and keeps the acceleration estimate; ``hold`` keeps F_hat, so a = (P - b_v v - F)/M drops
    by 80 N / M: the piston's real acceleration under the held command."""
    est = _settled(_kalman())
    F0, v0 = est._x4, est._x1
    a0 = (est._x2 - est.bv * v0 - F0) / est.M
    m = Measurement(0.1, 300, 1.5e-3, 5.0e5 + 320.0 / S / 2, 5.0e5 - 320.0 / S / 2)
    est.resync(m, hold)
    assert est._x0 == m.position and est._x2 == pytest.approx(320.0)
    assert est._x1 == v0 and est._x3 == 0.0 and est._x5 == 0.0
    a1 = (est._x2 - est.bv * est._x1 - est._x4) / est.M
    if hold:
        assert est._x4 == F0
        assert a1 - a0 == pytest.approx((320.0 - P_of(F0, a0, v0, est)) / est.M)
    else:
        assert est._x4 == pytest.approx(F0 + 320.0 - P_of(F0, a0, v0, est))
        assert a1 == pytest.approx(a0)
    # the default argument is today's path
    est2 = _settled(_kalman())
    est2.resync(m)
    est3 = _settled(_kalman())
    est3.resync(m, False)
    assert est2.x == est3.x


def P_of(F, a, v, est):
    """The pneumatic force before the gap, from the state's own balance."""
    return est.M * a + est.bv * v + F


def _cfg(*sets, configs=("configs/sim.yaml",)):
    return config.load([os.path.join(ROOT, c) for c in configs], list(sets), typed=False)


def test_only_the_cascade_with_a_kalman_holds_the_force():
    assert build_controller(_cfg()).gap_hold_force is False                 # the key's default
    assert build_controller(_cfg("controller.cascade.gap_force=hold")).gap_hold_force is True
    # exact states (the arming prediction's model) have no force state: the old path
    assert build_controller(_cfg("controller.cascade.gap_force=hold", "controller.estimator=exact",
                                 "sensors.ideal=true")).gap_hold_force is False
    # ismc / ism_sign never read it: their gap path is the same code as before
    for kind in ("ismc", "ism_sign"):
        assert build_controller(_cfg(f"controller.kind={kind}", "controller.cascade.gap_force=hold")).gap_hold_force is False


def _run(*sets, configs=("configs/sim.yaml",)):
    """``epneu-run --config C --fast --no-record --set ...`` in this process (the session, as the
    console script runs it): the summary as JSON."""
    sets = [*session.command_line_sets(fast=True, no_record=True), *sets]
    s = session.run_experiment(session.ConfigSource(tuple(os.path.join(ROOT, c) for c in configs), tuple(sets)).load())
    assert s.exit_code() == 0, s.problem()
    return s.to_json()


STALL_10MS_AT_3 = "sim.faults=[{kind: stall, start: 3.0, duration: 0.01}]"
NO_NOTCH = "controller.cascade.notch_hz=0"      # the main job before round 6c


def test_a_10ms_stall_on_the_main_job_costs_less_with_the_force_held():
    """The main job stalled 10 ms at 3.0 s, supervisor on (issue 24's stall row). Today's
    re-synchronisation books the 90 N that the held command took out of P to the load
    (F_hat 390 -> 299 N against a true 432 N: research/stall_trace.py), so P_d is 130 N short
    and the piston overshoots: 0.984 mm after tF. With the force held: 0.726 mm (over noise
    seeds 1-6: 0.714-0.750 against 0.853-0.987). Bounds with margin either way; no fault. On
    the main job as round 6b measured it, without the notch (round 6c), which the main job
    took later."""
    today = _run(STALL_10MS_AT_3, NO_NOTCH)
    held = _run(STALL_10MS_AT_3, NO_NOTCH, "controller.cascade.gap_force=hold")
    for s in (today, held):
        assert s["faults"] == [] and s["timing"]["overruns"] == 10
        assert not s["backend"]["end_stop_hit"]
    assert today["tracking"]["max_abs_sigma_after_tf"] >= 0.90e-3      # measured 0.984 mm
    assert held["tracking"]["max_abs_sigma_after_tf"] <= 0.80e-3       # measured 0.726 mm


def test_without_a_stall_the_option_changes_nothing():
    """The key acts only on a gap: the main job's run (sine tF = 2, no stall) is the same to
    the last digit with it on."""
    a = _run("loop.duration=4")
    b = _run("loop.duration=4", "controller.cascade.gap_force=hold")
    assert a["tracking"] == b["tracking"] and a["control"] == b["control"]

"""controller.compensation, each piece alone: the valve's dead-band inverse and null offset,
the smoothed Stribeck friction and its feed-forward in the jerk channel (docs/control.md,
"Compensation"). The closed loop on the bench twin is tests/test_twin_control.py."""
import math

import pytest

from epneu_rt import config
from epneu_rt.control.controller import build_controller
from epneu_rt.control.model import dead_zone, dead_zone_inverse, friction_force
from hal.base import Measurement


# --- the valve -----------------------------------------------------------------------
def test_dead_zone_inverse_exact_values():
    d = 0.02
    assert dead_zone_inverse(0.5, d) == 0.52
    assert dead_zone_inverse(-0.5, d) == -0.52
    assert dead_zone_inverse(0.0, d) == 0.0
    assert dead_zone_inverse(1e-9, d) == 0.02 + 1e-9
    assert dead_zone(0.52, d) == pytest.approx(0.5, abs=1e-15)
    assert dead_zone(0.015, d) == 0.0 and dead_zone(-0.02, d) == 0.0
    assert dead_zone(-0.03, d) == pytest.approx(-0.01, abs=1e-15)
    for k in range(-200, 201):
        u = k * 1e-3
        assert dead_zone(dead_zone_inverse(u, d), d) == pytest.approx(u, abs=1e-15)
    # half-width 0 is the identity, bit for bit
    for u in (-1.3, -1e-300, 0.0, 2.5e-7, 9.99):
        assert dead_zone_inverse(u, 0.0) == u and dead_zone(u, 0.0) == u


def _cfg(**comp):
    return config.build(config.merge(config.load_file("configs/ideal.yaml"),
                                     {"controller": {"compensation": comp}}), [], "configs")


def _meas(t, y, p_P=5.2e5, p_N=4.9e5):
    return Measurement(t, int(round(t * 1000)), y, p_P, p_N)


def _pair(**comp):
    a, b = build_controller(_cfg()), build_controller(_cfg(**comp))
    m0 = _meas(0.0, 0.0, 5.0157e5, 5.0157e5)
    a.arm(0.0, m0)
    b.arm(0.0, m0)
    return a, b


def test_valve_compensation_sends_the_inverse_and_tells_the_observer_the_opening():
    """The command is dead_zone_inverse(u) - valve_offset for the law's u, and what the
    observer is told it applied is the opening dead_zone(command + offset) = u."""
    off, d = 0.03, 0.02
    plain, comp = _pair(valve_offset=off, valve_dead_zone=d)
    m = _meas(0.001, 2e-6)
    u = plain.step(0.001, m)
    uc = comp.step(0.001, m)
    assert u != 0.0
    assert uc == dead_zone_inverse(u, d) - off
    assert comp.u_unsat == uc and comp.u == uc
    assert comp.opening == pytest.approx(u, abs=1e-15)
    assert comp._ubar_applied == pytest.approx(plain._ubar_applied, rel=1e-12)
    # the safe state (0 V sent): the valve still opens by the offset, beyond the dead band
    comp.applied(0.0)
    assert comp.opening == pytest.approx(off - d, abs=1e-15)


def test_valve_compensation_saturates_the_command_not_the_opening():
    plain, comp = _pair(valve_offset=-0.5, valve_dead_zone=0.5)
    for c in (plain, comp):
        c.u_max = 0.8
    m = _meas(0.001, -0.02)          # far behind: the law wants a large opening
    uc = comp.step(0.001, m)
    assert abs(uc) <= 0.8


def test_compensation_off_is_the_law_bit_for_bit():
    plain, comp = _pair(valve_offset=0.0, valve_dead_zone=0.0, coulomb_friction=0.0, static_friction=0.0)
    for k in range(1, 300):
        t = k * 1e-3
        m = _meas(t, 1e-6 * (k % 5), 5.0157e5 + 30.0 * k, 5.0157e5 - 20.0 * k)
        assert plain.step(t, m) == comp.step(t, m)
        assert plain.delta_hat == comp.delta_hat


# --- friction ------------------------------------------------------------------------
def test_friction_force_values_and_derivative():
    Fc, Fs, vs, eps = 60.0, 90.0, 0.01, 1e-3
    assert friction_force(0.0, Fc, Fs, vs, eps) == (0.0, pytest.approx((Fs) / eps))
    F, _ = friction_force(0.5, Fc, Fs, vs, eps)          # far past the Stribeck band: Coulomb
    assert F == pytest.approx(Fc, rel=1e-12)
    F, _ = friction_force(-0.5, Fc, Fs, vs, eps)
    assert F == pytest.approx(-Fc, rel=1e-12)
    F, _ = friction_force(vs, Fc, Fs, vs, eps)            # at v_s: 60 + 30/e, tanh(10) ~ 1
    assert F == pytest.approx(math.tanh(10.0) * (Fc + (Fs - Fc) / math.e), rel=1e-14)
    assert F == pytest.approx(71.036, abs=1e-3)
    F, _ = friction_force(eps, Fc, Fs, vs, eps)           # at the smoothing width: tanh(1) of the peak
    assert F == pytest.approx(math.tanh(1.0) * (Fc + (Fs - Fc) * math.exp(-0.01)), rel=1e-14)
    for v in (-0.03, -0.004, -3e-4, 2e-4, 0.0015, 0.008, 0.02):
        h = 1e-8
        fd = (friction_force(v + h, Fc, Fs, vs, eps)[0] - friction_force(v - h, Fc, Fs, vs, eps)[0]) / (2 * h)
        assert friction_force(v, Fc, Fs, vs, eps)[1] == pytest.approx(fd, rel=1e-5)
    # no peak when static <= coulomb, nothing when both are 0
    assert friction_force(0.005, 60.0, 40.0, vs, eps)[0] == pytest.approx(60.0 * math.tanh(5.0), rel=1e-14)
    assert friction_force(0.005, 0.0, 0.0, vs, eps) == (0.0, 0.0)


@pytest.mark.parametrize("mode", ["reference", "nominal", "estimated"])
def test_friction_feedforward_is_the_friction_force_difference_in_the_jerk_channel(mode):
    """Psi carries -(F_f(now) - F_f(last))/(M dt) of the smoothed Stribeck force along the
    chosen motion, and its sum over the run is F_f(t) - F_f(arming): the pneumatic force the
    law adds is the friction of that motion."""
    Fc, Fs, vs, eps = 60.0, 90.0, 0.01, 1e-3
    plain, comp = _pair(coulomb_friction=Fc, static_friction=Fs, stribeck_velocity=vs,
                        friction_smoothing=eps, friction_velocity=mode)
    M, dt = 3.4, 1e-3
    total = 0.0
    F_first = None
    for k in range(1, 2001):          # 2 s: the reference reverses at pi/2
        t = k * dt
        m = _meas(t, 0.04 * math.sin(t))
        plain.step(t, m)
        comp.step(t, m)
        jerk = plain.psi - comp.psi
        if mode == "reference":
            F = friction_force(0.04 * math.cos(t), Fc, Fs, vs, eps)[0]
            assert comp.friction_hat == pytest.approx(F, rel=1e-12)
        elif mode == "estimated":
            assert comp.friction_hat == pytest.approx(friction_force(comp.v_hat, Fc, Fs, vs, eps)[0], rel=1e-12)
        if F_first is None:
            F_first = comp.friction_hat
            assert jerk == 0.0          # the first cycle: no difference yet
        total += jerk * M * dt
    assert total == pytest.approx(comp.friction_hat - F_first, abs=1e-9)
    if mode == "reference":
        v2 = 0.04 * math.cos(2.0)     # -16.6 mm/s: past the reversal, back on the Stribeck curve
        assert comp.friction_hat == pytest.approx(-(Fc + (Fs - Fc) * math.exp(-(v2 / vs) ** 2)) * math.tanh(-v2 / eps),
                                                  rel=1e-9)
        assert F_first == pytest.approx(friction_force(0.04 * math.cos(dt), Fc, Fs, vs, eps)[0], rel=1e-12)
    if mode == "nominal":
        # the nominal motion starts at rest (arming) and ends on the reference's
        assert abs(F_first) < 5.0
        assert comp.friction_hat == pytest.approx(friction_force(plain.traj.state[1] + 0.04 * math.cos(2.0), Fc, Fs,
                                                                 vs, eps)[0], abs=2.0)


def test_friction_feedforward_off_after_a_gap():
    plain, comp = _pair(coulomb_friction=60.0, friction_velocity="reference")
    for k in range(1, 50):
        t = k * 1e-3
        comp.step(t, _meas(t, 0.0))
        plain.step(t, _meas(t, 0.0))
    t = 0.3                           # a 250 ms gap: no impulse for the friction jump it hides
    comp.step(t, _meas(t, 0.0))
    plain.step(t, _meas(t, 0.0))
    assert comp.gaps == 1
    assert comp.psi == plain.psi

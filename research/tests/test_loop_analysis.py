"""The loop analysis's pieces against closed forms, and its linearised controller against the
real controller (epneu_rt.control) stepped with small signals."""
import sys
from pathlib import Path

# research/ is not a package: its modules are imported from the folder (no conftest.py here:
# tests/ imports its own `conftest` by name)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import math

import numpy as np
import pytest

import control as ct
import loop_analysis as la

ROOT = Path(__file__).resolve().parents[2]
T = 1e-3


def test_margins_of_a_sampled_integrator_with_one_sample_of_delay():
    # L(z) = k T / (z (z - 1)) at z = e^{j theta}: |L| = kT / (2 sin(theta/2)), phase
    # -(90 deg + 3 theta/2): crossover where 2 sin(theta_c/2) = kT, PM = 90 deg - 3 theta_c/2;
    # phase -180 deg at theta = pi/3, where |L| = kT: GM = 1/(kT); closed loop z^2 - z + kT = 0
    k = 100.0
    P = ct.series(la.delay(1, T), ct.c2d(ct.ss(ct.tf([1.0], [1.0, 0.0])), T, "zoh"))
    C = ct.ss([], [], [], [[-k]], T)
    r = la.analyse_loop(P, C)
    th_c = 2.0 * math.asin(k * T / 2)
    assert r.gain_crossover_hz == pytest.approx(th_c / (2 * math.pi * T), rel=1e-4)
    assert r.phase_margin_deg == pytest.approx(90.0 - math.degrees(1.5 * th_c), abs=1e-3)
    assert r.phase_crossover_hz == pytest.approx(1.0 / (6 * T), rel=1e-5)
    assert r.gain_margin_db == pytest.approx(20 * math.log10(1.0 / (k * T)), abs=1e-3)
    assert r.closed_loop_max_abs_pole == pytest.approx((1 + math.sqrt(1 - 4 * k * T)) / 2, abs=1e-9)
    assert r.stable


def test_an_unstable_loop_is_reported_unstable():
    k = 2500.0     # kT = 2.5 > 2: the pole at 1 - kT = -1.5
    P = ct.c2d(ct.ss(ct.tf([1.0], [1.0, 0.0])), T, "zoh")
    r = la.analyse_loop(P, ct.ss([], [], [], [[-k]], T))
    assert not r.stable
    assert r.closed_loop_max_abs_pole == pytest.approx(1.5, abs=1e-9)
    assert r.unstable_pole_hz == pytest.approx(500.0)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_the_delay_is_n_samples_of_phase(n):
    d = la.delay(n, T)
    for f in (10.0, 37.0, 120.0):
        w = 2 * math.pi * f
        g = complex(d(np.exp(1j * w * T)))
        assert abs(g) == pytest.approx(1.0, abs=1e-12)
        assert np.angle(g) == pytest.approx(np.angle(np.exp(-1j * n * w * T)), abs=1e-12)


def test_lag_of_delays_and_hold_without_spool_is_linear_in_frequency():
    b = la.Bench(valve_hz=0.0, delay_command=1, delay_measurement=1, period=T)
    assert la.lag_deg(b, 40.0) == pytest.approx(360 * 40 * T * 2.5)
    # the spool at its own frequency adds 90 deg
    b = la.Bench(valve_hz=60.0, valve_zeta=0.7, delay_command=0, delay_measurement=0, period=T)
    assert la.lag_deg(b, 60.0) == pytest.approx(90.0 + 360 * 60 * T * 0.5)


def test_max_crossover_meets_its_phase_margin():
    b = la.Bench(valve_hz=60.0, valve_zeta=0.7, delay_command=1, delay_measurement=1, period=T)
    f = la.max_crossover_hz(b, 45.0, -90.0)
    assert 90.0 - la.lag_deg(b, f) == pytest.approx(45.0, abs=1e-6)


@pytest.mark.parametrize("A", [0.021, 0.03, 0.1, 1.0])
def test_describing_function_of_a_dead_zone_against_its_closed_form(A):
    d = 0.02

    def f(x):
        return la.dead_zone(x, d)

    f.vectorised = True
    assert la.describing_function(f, A) == pytest.approx(la.dead_zone_df(A, d), abs=1e-5)
    assert la.dead_zone_df(0.01, d) == 0.0


def test_observer_nonlinearity_is_linear_inside_its_boundary_layer_and_square_root_far_out():
    k1, k2 = 356.4, 377.2
    lim = T * T * k2
    n_h, n_s = la.observer_df(0.5 * lim, T, k1, k2)
    assert n_h == pytest.approx(1.0, abs=1e-9) and n_s == pytest.approx(1.0, abs=1e-9)
    # far out h(xi) ~ T k1 sqrt|xi| sign xi: DF = (2 T k1 / (pi sqrt A)) int_0^pi sin^1.5 = 1.1128 T k1 / sqrt A
    A = 1e4 * (T * k1) ** 2
    n_h, n_s = la.observer_df(A, T, k1, k2)
    integral = math.sqrt(math.pi) * math.gamma(1.25) / math.gamma(1.75)
    assert n_h == pytest.approx(2 * T * k1 / (math.pi * math.sqrt(A)) * integral, rel=0.02)
    assert n_s == pytest.approx(4 * lim / (math.pi * A), rel=1e-3)      # a relay of height lim
    # and h is the implicit step's exact solution: e = xi - h solves e + T k1 sqrt|e| sign e + T^2 k2 sign e = xi
    for xi in (0.5 * lim, 3 * lim, 0.01, 2.0, -7.0):
        e = xi - float(la.observer_h(xi, T, k1, k2))
        lhs = e + T * k1 * math.sqrt(abs(e)) * math.copysign(1, e) + (lim * math.copysign(1, e) if e else 0)
        assert (e == 0 and abs(xi) <= lim) or lhs == pytest.approx(xi, rel=1e-9)


def _sim_cfg(*sets):
    from epneu_rt import config

    # setting G on the twin (the main job before issue 27 item 3; configs/sim.yaml is now the force cascade)
    return config.load([str(ROOT / "configs" / "twin.yaml"), str(ROOT / "configs" / "twin-tuned.yaml")],
                       ["reference={kind: constant, value: 0.0}", "controller.compensation.valve_offset=0",
                        "controller.compensation.valve_dead_zone=0", *sets])


def test_the_linearised_ismc_is_the_real_controller_for_small_signals():
    """configs/sim.yaml's controller (valve compensation off: a dead band is not linear; the
    reference 0, so the nominal trajectory is 0 and u_n = -K x) stepped by epneu_rt itself with
    small measurement perturbations about the operating point, against ismc_controller()."""
    from hal.base import Measurement
    from epneu_rt.control.controller import build_controller

    cfg = _sim_cfg()
    b = la.bench_from_config(cfg)
    op = la.operating_point(b)
    g = la.ismc_gains_from_config(cfg, op)
    C = la.ismc_controller(g, outputs=("u", "xi"))
    ctl = build_controller(cfg)
    ctl.arm(0.0, Measurement(0.0, 0, op.y, op.p_P, op.p_N))
    rng = np.random.default_rng(3)
    n = 400
    dm = np.column_stack([1e-10 * rng.standard_normal(n).cumsum(), 2e-4 * rng.standard_normal(n),
                          2e-4 * rng.standard_normal(n)])
    u_real = np.empty(n)
    for k in range(n):
        m = Measurement(k * T, k, op.y + dm[k, 0], op.p_P + dm[k, 1], op.p_N + dm[k, 2])
        u_real[k] = ctl.step(k * T, m)
    x = np.zeros(C.nstates)
    u_lin, xi = np.empty(n), np.empty(n)
    for k in range(n):
        out = C.C @ x + C.D @ dm[k]
        u_lin[k], xi[k] = out
        x = C.A @ x + C.B @ dm[k]
    assert np.abs(xi).max() < T * T * g.k2          # stayed inside the observer's boundary layer
    assert np.abs(u_real).max() > 1e-6              # the test drove something
    assert np.abs(u_real - u_lin).max() <= 1e-6 * np.abs(u_real).max()


def test_the_linear_plant_is_the_twin_plant_for_small_signals():
    """The sim backend's plant (no friction: a Coulomb force is not linear; spool and ZOH as
    configured, no delay here) driven with a small random command, against plant_discrete()."""
    from epneu_rt.assemble import build_backend

    cfg = _sim_cfg("plant.coulomb_friction=0", "plant.static_friction=0", "plant.valve.dead_zone=0",
                   "plant.valve.offset=0", "sim.delay_cycles.command=0", "sim.delay_cycles.measurement=0",
                   "sensors.ideal=true", "disturbance=[]")
    b = la.bench_from_config(cfg)
    op = la.operating_point(b)
    P = la.plant_discrete(b, op)
    backend = build_backend(cfg)
    world = backend.world
    world.reset()
    plant = world.plant if hasattr(world, "plant") else world.world.plant
    n = 300
    rng = np.random.default_rng(5)
    u = 1e-3 * rng.standard_normal(n)
    y_real = np.empty((n, 3))
    for k in range(n):
        y_real[k] = (plant.y, plant.p_P, plant.p_N)
        world.advance(T, u[k])
    x = np.zeros(P.nstates)
    y_lin = np.empty((n, 3))
    for k in range(n):
        y_lin[k] = P.C @ x + (P.D @ [u[k]]).ravel() * 0
        x = P.A @ x + (P.B @ [u[k]]).ravel()
    d = y_real - np.array([op.y, op.p_P, op.p_N])
    # the pressure difference and the position are linear in u at the symmetric point; each
    # chamber alone is not (psi(+) != psi(-): the mean pressure rectifies the command)
    dp_real, dp_lin = d[:, 1] - d[:, 2], y_lin[:, 1] - y_lin[:, 2]
    assert np.abs(dp_real).max() > 1.0               # the pressures moved by Pa
    assert np.abs(d[:, 0] - y_lin[:, 0]).max() <= 0.01 * np.abs(d[:, 0]).max()
    assert np.abs(dp_real - dp_lin).max() <= 0.01 * np.abs(dp_real).max()


def test_the_cascade_is_a_force_loop_under_a_pid_on_position():
    b = la.Bench(area=0.0045, period=T)
    op = la.OperatingPoint(0.0, 5e5, 5e5)
    k_p, kp, kd, ki = 0.03, 6e4, 200.0, 1e5
    C = la.cascade_controller(b, op, k_p, kp, kd, ki, force_filter_hz=0.0, velocity_filter_hz=50.0)

    def run(m, n):
        x = np.zeros(C.nstates)
        for _ in range(n):
            u = float((C.C @ x + C.D @ m)[0])
            x = C.A @ x + C.B @ m
        return u

    # a held force error alone: u = -k_p S dp at once (no filter)
    assert run(np.array([0.0, 100.0, 0.0]), 1) == pytest.approx(-k_p * 0.0045 * 100.0)
    # a held position error: the velocity term decays, the integral grows by T ki y a cycle
    y0, n = 1e-4, 200
    expected = -k_p * (kp * y0 + ki * n * T * y0)
    assert run(np.array([y0, 0.0, 0.0]), n) == pytest.approx(expected, rel=1e-9)


SETTING_G = [str(ROOT / "configs" / "twin.yaml"), str(ROOT / "configs" / "twin-tuned.yaml")]


def test_the_describing_function_predicts_the_cycle_that_epneu_run_shows(tmp_path):
    """Setting G on the twin (configs/twin.yaml + twin-tuned.yaml: today's configs/sim.yaml,
    tests/test_twin.py): the DF cycle's frequency and command amplitude against the cycle a real
    `epneu-run --fast` run records (u after tF, 20-60 Hz: its power-weighted frequency and its
    band as one sine). Measured here (6 s run): 41.5 Hz against 37.8 Hz, 1.96 V against 1.37 V."""
    import subprocess

    import metrics
    from epneu_rt import config
    from epneu_rt.record import read_cycles

    cfg = config.load(SETTING_G)
    b = la.bench_from_config(cfg)
    op = la.operating_point(b)
    lc = la.limit_cycle(la.plant_discrete(b, op), la.ismc_gains_from_config(cfg, op))
    assert lc.found
    out = tmp_path / "g.mcap"
    exe = Path(sys.executable).parent / "epneu-run"
    cmd = [str(exe)] + [a for c in SETTING_G for a in ("--config", c)] + [
        "--fast", "--quiet", "--duration", "6", "--output", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    log = read_cycles(str(out), ["t", "u", "flags"])
    sel = (log.data[:, 0] >= cfg["controller"]["tf"]) & ((log.data[:, 2].astype(int) & 32) == 0)
    u = log.data[sel, 1]
    U = np.abs(np.fft.rfft(u)) ** 2
    f = np.fft.rfftfreq(u.size, T)
    band = (f > 20.0) & (f <= 60.0)
    f_measured = float((f[band] * U[band]).sum() / U[band].sum())
    amp_measured = math.sqrt(2.0) * metrics.band_rms(u, T, 20.0, 60.0)
    assert abs(lc.frequency_hz - f_measured) <= 0.2 * f_measured
    assert 0.7 <= lc.u_amplitude / amp_measured <= 1.6      # 1.43 here

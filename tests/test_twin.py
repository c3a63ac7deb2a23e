"""The bench twin (issue 12, part 1): friction with stick-slip, valve dynamics, dead zone,
null offset, flow scale, link delay, sensor offsets, equilibrium start.

Every effect at its off value must leave today's plant (the fast path) untouched; each
effect is checked against what it should do, and the stick/slip integration against
finer sub-steps.
"""
import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from epneu_rt import _build, config
from epneu_rt.control.model import BenchParams
from epneu_rt.errors import ConfigError
from epneu_rt.sim.delay import DelayedWorld
from epneu_rt.sim.effects import PlantEffects
from epneu_rt.sim.plant import Disturbance, Plant, TwinPlant
from epneu_rt.sim.sensors import SensorModel
from epneu_rt.sim.world import SimWorld, plant_from_config, world_from_config

ROOT = Path(__file__).resolve().parents[1]
NO_FORCE: list = []


def twin(sub=4, dist=NO_FORCE, **fx):
    """The twin plant with the effects ``fx`` changed from the schema's values (all off)."""
    cfg = config.build({"disturbance": dist, "sim": {"substeps": sub}})
    effects = dataclasses.replace(PlantEffects.from_config(cfg), **fx)
    return TwinPlant(BenchParams.from_config(cfg["plant"]), Disturbance(cfg["disturbance"]), sub, effects)


def run_open_loop(p, u, T, dt=1e-3):
    out = []
    for k in range(int(round(T / dt))):
        p.advance(dt, u(k * dt))
        out.append((p.y, p.v, p.p_P, p.p_N))
    return np.array(out)


# --- the fast path ---------------------------------------------------------------------------
def test_every_effect_off_is_todays_plant_and_world():
    cfg = config.build()
    assert type(plant_from_config(cfg)) is Plant
    assert type(world_from_config(cfg)) is SimWorld
    assert PlantEffects.from_config(cfg).off
    # any single effect switches to the twin
    for over in ({"plant": {"coulomb_friction": 1.0}}, {"plant": {"static_friction": 1.0}},
                 {"plant": {"valve": {"bandwidth_hz": 60.0}}}, {"plant": {"valve": {"dead_zone": 0.01}}},
                 {"plant": {"valve": {"offset": 0.01}}}, {"plant": {"valve": {"flow_scale": 0.1}}},
                 {"disturbance": [{"kind": "constant", "amplitude": 300.0}]}):
        assert type(plant_from_config(config.build(over))) is TwinPlant, over
    # the start: the default (equilibrium) with no load at t = 0 (500 sin 0.5t) is the fast path's
    # start; under a load at t = 0 only `unbalanced` is (equal pressures, today's start)
    assert PlantEffects.from_config(cfg).start == "equilibrium"
    loaded = {"disturbance": [{"kind": "constant", "amplitude": 300.0}], "plant": {"start": "unbalanced"}}
    assert type(plant_from_config(config.build(loaded))) is Plant
    assert isinstance(world_from_config(config.build({"sim": {"delay_cycles": {"command": 1}}})), DelayedWorld)


def test_twin_with_effects_off_reproduces_the_plant():
    """The twin's integrator with nothing switched on is eq. (1)'s RK4 of Plant."""
    dist = [{"kind": "sine", "amplitude": 500.0, "omega": 0.5}, {"kind": "constant", "amplitude": 40.0}]
    cfg = config.build({"disturbance": dist})
    a = Plant(BenchParams.from_config(cfg["plant"]), Disturbance(cfg["disturbance"]), 4)
    b = twin(dist=dist, start="unbalanced")    # Plant's start: equal pressures under the 40 N
    u = lambda t: 0.08 * math.sin(3.0 * t) - 0.01
    ya, yb = run_open_loop(a, u, 1.0), run_open_loop(b, u, 1.0)
    assert np.abs(ya[:, 0] - yb[:, 0]).max() < 1e-12
    assert np.abs(ya[:, 2:] - yb[:, 2:]).max() < 1e-6     # Pa


# --- friction and stick-slip -------------------------------------------------------------------
FRICTION = dict(coulomb_friction=50.0, static_friction=80.0, stribeck_velocity=0.01)


def test_breakaway_at_the_static_friction_under_a_slowly_rising_force():
    """Valve closed, both chambers at the u = 0 pressure: the drive force is -F_ext alone. A
    force rising at 100 N/s moves the carriage exactly when it reaches the breakaway force."""
    A, w = 200.0, 0.5   # F_ext = -A sin(w t): the drive force rises as A w t, 100 N/s
    p = twin(dist=[{"kind": "sine", "amplitude": -A, "omega": w}], **FRICTION)
    assert p.stuck
    t_star = math.asin(80.0 / A) / w   # 0.823 s
    for _ in range(800):
        p.advance(1e-3, 0.0)
    assert p.stuck and p.y == 0.0 and p.v == 0.0
    while p.t < 0.826:
        p.advance(1e-3, 0.0)
    assert not p.stuck and p.v > 0.0 and p.y > 0.0
    # located inside the sub-step (the pressures' own drift moves it by far less than 1 us)
    assert p.t_break == pytest.approx(t_star, abs=1e-6)
    # the closed chambers are an air spring: it stops again a few tens of ms later (stick-slip)
    while p.t < 0.9:
        p.advance(1e-3, 0.0)
    assert p.stuck and p.y > 0.0 and p.t_stop > p.t_break


def test_stays_stuck_below_the_breakaway_force():
    p = twin(dist=[{"kind": "sine", "amplitude": 0.95 * 80.0, "omega": 0.5}], **FRICTION)
    run_open_loop(p, lambda t: 0.0, 10.0)
    assert p.stuck and p.y == 0.0 and p.v == 0.0 and p.events == 0


def test_coulomb_only_breaks_away_at_the_coulomb_level():
    """static_friction <= coulomb_friction: no Stribeck peak, the breakaway force is Coulomb's."""
    p = twin(dist=[{"kind": "sine", "amplitude": -200.0, "omega": 0.5}], coulomb_friction=50.0, static_friction=20.0)
    run_open_loop(p, lambda t: 0.0, 0.6)
    assert p.t_break == pytest.approx(math.asin(50.0 / 200.0) / 0.5, abs=1e-6)


def test_sliding_carriage_stops_and_sticks():
    """Launched at 5 cm/s with nothing pushing: Coulomb friction stops it, and it stays stopped
    (the pneumatic spring's pull, < the breakaway force, cannot restart it)."""
    p = twin(**FRICTION)
    p.reset(v=0.05)
    assert not p.stuck and p.direction == 1.0
    run_open_loop(p, lambda t: 0.0, 0.3)
    assert p.stuck and p.v == 0.0
    assert abs(p.drive_force(0.0)) <= 80.0
    y_stop, t_stop = p.y, p.t_stop
    assert 0.0 < t_stop < 0.01 and y_stop > 0.0
    # an explicit sign() in RK4 would chatter around v = 0; here nothing moves after the stop
    run_open_loop(p, lambda t: 0.0, 0.5)
    assert p.y == y_stop and p.t_stop == t_stop


def test_stick_slip_converges_with_substeps():
    """Open loop with repeated stick-slip (valve dynamics, dead zone, offset, Stribeck friction
    and a reversing load): 4 sub-steps agree with 64 to 1e-8 m in position (measured 6.8e-9 m
    against 256 sub-steps), and the number of stick/slip events is the same."""
    dist = [{"kind": "sine", "amplitude": 200.0, "omega": 3.0}]
    fx = dict(FRICTION, valve_bandwidth_hz=60.0, valve_dead_zone=0.002, valve_offset=0.001)
    u = lambda t: 0.03 * math.sin(2 * math.pi * t)
    a, b = twin(4, dist, **fx), twin(64, dist, **fx)
    ya, yb = run_open_loop(a, u, 2.0), run_open_loop(b, u, 2.0)
    assert a.events == b.events >= 10
    assert np.abs(ya[:, 0] - yb[:, 0]).max() < 1e-8         # m
    assert np.abs(ya[:, 1] - yb[:, 1]).max() < 1e-5         # m/s
    assert np.abs(ya[:, 2:] - yb[:, 2:]).max() < 0.5        # Pa


def test_closed_loop_with_friction_converges_with_substeps():
    """The whole closed loop (exact states) on the twin: 4 against 64 sub-steps (measured
    3.7e-10 m)."""
    from epneu_rt.simulate import simulate

    over = {"sensors": {"ideal": True}, "plant": {"coulomb_friction": 15.0, "static_friction": 25.0}}
    a = simulate(config.build(over), 4.0)
    b = simulate(config.build(config.merge(over, {"sim": {"substeps": 64}})), 4.0)
    assert np.abs(a.col("y_true") - b.col("y_true")).max() < 1e-8


def test_ideal_sensor_acceleration_includes_friction():
    p = twin(**FRICTION)
    p.reset(v=0.05)
    a_twin = p.acceleration()
    q = twin()
    q.reset(v=0.05)
    assert a_twin == pytest.approx(q.acceleration() - (50.0 + 30.0 * math.exp(-25.0)) / 3.4, rel=1e-9)


def test_end_stop_holds_the_carriage_with_friction():
    p = twin(**FRICTION)
    run_open_loop(p, lambda t: 1.0, 1.0)
    assert p.y == pytest.approx(0.072) and p.at_stop and p.stuck and p.v == 0.0
    run_open_loop(p, lambda t: -1.0, 1.0)
    assert p.y == pytest.approx(-0.072) and p.stuck


# --- valve -------------------------------------------------------------------------------------
def test_valve_second_order_step_response():
    """The spool follows a 1 V step as a 2nd-order system (60 Hz, zeta 0.7)."""
    p = twin(valve_bandwidth_hz=60.0, valve_damping=0.7)
    wn, z = 2 * math.pi * 60.0, 0.7
    wd = wn * math.sqrt(1 - z * z)
    for k in range(1, 11):
        p.advance(1e-3, 1.0)
        t = k * 1e-3
        x = 1 - math.exp(-z * wn * t) * (math.cos(wd * t) + z / math.sqrt(1 - z * z) * math.sin(wd * t))
        assert p.x_s == pytest.approx(x, abs=1e-6)


def test_valve_lag_delays_the_motion():
    u = lambda t: 0.05
    fast, slow = twin(), twin(valve_bandwidth_hz=20.0)
    run_open_loop(fast, u, 0.05)
    run_open_loop(slow, u, 0.05)
    assert 0.0 < slow.y < fast.y


def test_dead_zone_blocks_small_commands():
    p = twin(valve_dead_zone=0.02)
    run_open_loop(p, lambda t: 0.019, 0.5)
    assert abs(p.y) < 1e-9
    q, r = twin(valve_dead_zone=0.02), twin()
    run_open_loop(q, lambda t: 0.05, 0.3)
    run_open_loop(r, lambda t: 0.03, 0.3)   # outside the band the opening is u - dead_zone
    assert q.y == pytest.approx(r.y, rel=1e-12)


def test_null_offset_is_a_command_bias():
    # (the equilibrium start would balance the offset's opening: compare from the same pressures)
    a, b = twin(valve_offset=0.02, start="unbalanced"), twin(start="unbalanced")
    ya = run_open_loop(a, lambda t: 0.01 * math.sin(5 * t), 0.5)
    yb = run_open_loop(b, lambda t: 0.01 * math.sin(5 * t) + 0.02, 0.5)
    assert np.array_equal(ya, yb)


def test_flow_scale_multiplies_the_opening():
    cfg = config.build({"disturbance": NO_FORCE})
    a = twin(flow_scale=0.1)
    b = Plant(BenchParams.from_config(cfg["plant"]), Disturbance(cfg["disturbance"]), 4)
    ya = run_open_loop(a, lambda t: 1.0, 0.3)
    yb = run_open_loop(b, lambda t: 0.1, 0.3)
    assert np.abs(ya - yb).max() < 1e-9 * np.abs(yb).max()


# --- start ---------------------------------------------------------------------------------------
def test_equilibrium_start_balances_the_load():
    F = 117.0
    dist = [{"kind": "constant", "amplitude": F}]
    p = twin(dist=dist, start="equilibrium")
    S = 0.0045
    assert S * (p.p_P - p.p_N) == pytest.approx(F, rel=1e-12)
    assert p.acceleration() == pytest.approx(0.0, abs=1e-9)
    # zero net mass flow at command 0
    assert p._net_flow(0.5 * (p.p_P + p.p_N), 0.5 * (p.p_P - p.p_N), 0.0) == pytest.approx(0.0, abs=1e-12)
    run_open_loop(p, lambda t: 0.0, 0.05)
    unbalanced = twin(dist=dist, start="unbalanced")   # the start before issue 12: equal pressures
    run_open_loop(unbalanced, lambda t: 0.0, 0.05)
    assert abs(p.y) < 1e-5 < abs(unbalanced.y)


def test_equilibrium_start_without_load_is_the_u0_pressure():
    p = twin(start="equilibrium")
    assert p.p_P == p.p_N == p.model.equilibrium_pressure()
    cfg = config.build({"plant": {"start": "equilibrium"}})   # F_ext(0) = 500 sin 0 = 0
    q = plant_from_config(cfg)
    assert q.p_P == q.p_N


def test_equilibrium_start_with_friction_is_stuck():
    p = twin(dist=[{"kind": "constant", "amplitude": 300.0}], start="equilibrium", **FRICTION)
    assert p.stuck
    p2 = twin(dist=[{"kind": "constant", "amplitude": 300.0}], start="unbalanced", **FRICTION)   # 300 N > 80 N
    assert not p2.stuck and p2.direction == -1.0


# --- link delay ----------------------------------------------------------------------------------
def _world(cfg):
    return SimWorld(plant_from_config(cfg), cfg["sensors"])


def test_command_delay_shifts_the_commands_the_valves_see():
    cfg = config.build()
    T = 1e-3
    us = [0.05 * math.sin(0.05 * k) for k in range(300)]
    for n in (1, 2, 4):
        delayed = DelayedWorld(_world(cfg), T, command=n, measurement=0)
        direct = _world(cfg)
        delayed.reset()
        direct.reset()
        for k, u in enumerate(us):
            delayed.advance(T, u)
            direct.advance(T, us[k - n] if k >= n else 0.0)
        assert delayed.plant.y == direct.plant.y and delayed.plant.p_P == direct.plant.p_P, n


def test_command_delay_by_time_not_by_call():
    """An overrun integrated in pieces, or a piece that straddles a change, sees the same commands."""
    cfg = config.build()
    T = 1e-3
    a, b = DelayedWorld(_world(cfg), T, 2, 0), DelayedWorld(_world(cfg), T, 2, 0)
    for w in (a, b):
        w.reset()
    for k in range(50):
        u = 0.01 * k
        a.advance(T, u)
        b.advance(0.4 * T, u)
        b.advance(0.6 * T, u)
    # the same commands; only the sub-steps differ (pieces of 0.4 and 0.6 periods)
    assert a.plant.y == pytest.approx(b.plant.y, abs=1e-10)
    c = DelayedWorld(_world(cfg), T, command=1, measurement=0)   # a delay one period shorter: visibly elsewhere
    c.reset()
    for k in range(50):
        c.advance(T, 0.01 * k)
    assert abs(c.plant.y - a.plant.y) > 1e-5


def test_measurement_delay_returns_the_sample_of_n_periods_ago():
    cfg = config.build({"sensors": {"ideal": True}})
    T = 1e-3
    w = DelayedWorld(_world(cfg), T, command=0, measurement=3)
    w.reset()
    seen, truth = [], []
    for k in range(20):
        m = w.sample(k)
        seen.append((m.seq, m.position, m.p_P))
        truth.append(w.plant.y)
        w.advance(T, 0.2)
    for k in range(3, 20):
        assert seen[k][0] == k and seen[k][1] == truth[k - 3]
    assert all(s[1] == truth[0] for s in seen[:4])


def test_measurement_delay_across_a_gap_gives_the_current_content():
    """A stall of the loop: no reads for 100 ms while the world moves on. The link kept
    delivering meanwhile, so the first read after the gap is not the last sample read before
    it (that made the Kalman filter see a 100 ms jump as one period's: v_hat -7.8 m/s, a
    speed_limit fault on the twin); then the delay resumes from there."""
    cfg = config.build({"sensors": {"ideal": True}})
    T = 1e-3
    w = DelayedWorld(_world(cfg), T, command=0, measurement=1)
    w.reset()
    for k in range(10):
        w.sample(k)
        w.advance(T, 0.2)
    before = w.sample(10).position
    w.advance(0.1, 0.2)                     # the gap: 100 periods, no read
    m = w.sample(11)
    assert m.position == w.plant.y != before
    w.advance(T, 0.2)
    m2 = w.sample(12)                        # one period behind again: the sample read after the gap
    assert m2.position == m.position != w.plant.y and m2.seq == 12


def test_delay_config_runs_through_the_loop(tmp_path):
    from epneu_rt.cli import run

    out = tmp_path / "s.json"
    cfg = config.build({"loop": {"mode": "fast", "duration": 3.0}, "record": {"enabled": False},
                        "sim": {"delay_cycles": {"command": 1, "measurement": 1}}})
    assert run(cfg, str(out)) == 0
    s = json.loads(out.read_text())
    assert s["faults"] == [] and s["tracking"]["max_abs_sigma_after_tf"] < 1e-3


# --- sensors -------------------------------------------------------------------------------------
def test_sensor_offsets():
    p = plant_from_config(config.build())
    p.y = 0.0123456789
    # the schema's sensors section (its offsets: 0), noiseless
    base = dict(config.as_dict(config.defaults())["sensors"], ideal=False, position_resolution=1e-6,
                pressure_noise=0.0, seed=0)
    m = SensorModel(dict(base, position_offset=0.001, pressure_offset=2000.0)).sample(p, 0)
    assert m.position == pytest.approx(0.013346, abs=1e-12)
    assert m.p_P == p.p_P + 2000.0 and m.p_N == p.p_N + 2000.0 and m.true_position == p.y
    m0 = SensorModel(base).sample(p, 0)   # the schema's offsets (0): the readings untouched
    assert m0.position == pytest.approx(0.012346, abs=1e-12) and m0.p_P == p.p_P
    mi = SensorModel(dict(base, ideal=True, position_offset=-0.002)).sample(p, 0)
    assert mi.position == p.y - 0.002


# --- configuration ---------------------------------------------------------------------------------
def test_config_keys_and_defaults():
    cfg = config.build()
    assert cfg["plant"]["coulomb_friction"] == 0.0 and cfg["plant"]["static_friction"] == 0.0
    assert cfg["plant"]["stribeck_velocity"] == 0.01 and cfg["plant"]["start"] == "equilibrium"
    assert cfg["plant"]["valve"] == {"bandwidth_hz": 0.0, "damping": 0.7, "dead_zone": 0.0, "offset": 0.0,
                                     "flow_scale": 1.0}
    assert cfg["sim"]["delay_cycles"] == {"command": 0, "measurement": 0}
    assert cfg["sensors"]["position_offset"] == 0.0 and cfg["sensors"]["pressure_offset"] == 0.0
    assert "coulomb_friction" not in BenchParams.__dataclass_fields__   # the controller's model never sees them
    with pytest.raises(ConfigError, match="plant.start"):
        config.build({"plant": {"start": "balanced"}})
    with pytest.raises(ConfigError, match="plant.valve.flow_scale"):
        config.build({"plant": {"valve": {"flow_scale": 0.0}}})
    with pytest.raises(ConfigError, match="sim.delay_cycles.command"):
        config.build({"sim": {"delay_cycles": {"command": 1.5}}})
    assert config.build(sets=["plant.valve.bandwidth_hz=60"])["plant"]["valve"]["bandwidth_hz"] == 60.0


MAIN_JOB_CHAIN = ("configs/twin.yaml", "configs/twin-tuned.yaml", "configs/twin-load.yaml", "configs/twin-cascade.yaml",
                  "configs/twin-load-cascade.yaml")


def test_main_job_is_the_twin_with_its_load_and_the_loaded_cascade():
    """configs/sim.yaml (the README's main job) is configs/twin.yaml with the overlays merged
    over it (setting G, the load actuator, the force cascade, its loaded-bench calibration),
    written out as one file: they must not drift apart. The former main job, setting G on the
    exact F_ext, stays twin.yaml + twin-tuned.yaml."""
    merged = config.as_dict(config.load([str(ROOT / c) for c in MAIN_JOB_CHAIN]))
    main = config.as_dict(config.load(str(ROOT / "configs/sim.yaml")))
    for c in (merged, main):
        c.pop("_base_dir", None)
        c["record"].pop("path")
    assert main == merged
    assert main["plant"]["coulomb_friction"] > 0 and main["plant"]["valve"]["bandwidth_hz"] > 0
    assert main["plant"]["load_actuator"]["kind"] == "pid_cylinder" and main["load"]["enabled"]
    assert main["controller"]["kind"] == "force_cascade"
    former = config.as_dict(config.load([str(ROOT / "configs/twin.yaml"), str(ROOT / "configs/twin-tuned.yaml")]))
    assert former["controller"]["kind"] == "ismc" and former["plant"]["load_actuator"]["kind"] == "ideal"


def test_twin_config_runs_every_effect():
    cfg = config.load(str(ROOT / "configs/twin.yaml"))
    fx = PlantEffects.from_config(cfg)
    assert fx.coulomb_friction > 0 and fx.static_friction > fx.coulomb_friction and fx.valve_bandwidth_hz > 0
    assert fx.valve_dead_zone > 0 and fx.valve_offset != 0 and fx.flow_scale < 1.0 and fx.start == "equilibrium"
    w = world_from_config(cfg)
    assert isinstance(w, DelayedWorld) and isinstance(w.plant, TwinPlant)


# --- compiled build ----------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.skipif(_build.pure_requested(), reason="EPNEU_PURE_PYTHON set: the pure source is under test")
def test_twin_compiled_equals_pure(tmp_path):
    """configs/twin.yaml through epneu-run --fast, compiled and pure: the same numbers."""
    out = {}
    for pure in (False, True):
        env = dict(os.environ)
        env.pop(_build.PURE_ENV, None)
        if pure:
            env[_build.PURE_ENV] = "1"
        path = tmp_path / f"{pure}.json"
        cmd = [sys.executable, "-m", "epneu_rt.cli", "--config", str(ROOT / "configs/twin.yaml"), "--fast",
               "--duration", "3", "--quiet", "--no-record", "--summary", str(path),
               "--set", "safety.enabled=false"]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
        assert p.returncode in (0, 3), p.stderr[-2000:]
        s = json.loads(path.read_text())
        assert s["build"]["compiled"] is (not pure)
        out[pure] = (s["tracking"], s["control"])
    assert out[False] == out[True]


def test_arming_predicts_with_the_controllers_model_not_the_twin():
    """The arming prediction (the controller's own model) ignores the twin's effects."""
    from epneu_rt import arming

    tw = config.load(str(ROOT / "configs/twin.yaml"))
    ideal = config.replace(config.load(str(ROOT / "configs/ideal.yaml")),   # the twin's controller
                           {"controller": {"model": config.as_dict(tw)["controller"]["model"]}})   # knows the flow scale
    init = (0.0, 0.0, 5.0e5, 5.0e5)
    assert arming.predict(tw, init) == arming.predict(ideal, init)
    # and that model is the plant's polynomials with the twin's flow scale: psi x 0.1
    p = config.DEFAULTS["plant"]
    assert tw["controller"]["model"]["psi_plus"] == [c * 0.1 for c in p["psi_plus"]]
    assert tw["controller"]["model"]["psi_minus"] == [c * 0.1 for c in p["psi_minus"]]


def test_emulator_runs_the_twin_world():
    """The CAN bench emulator gets the twin through world_from_config (lockstep, virtual bus)."""
    import threading

    from epneu_rt.sim.emulator import BenchEmulator
    from epneu_rt.assemble import socketcan_backend

    data = config.load_file(str(ROOT / "configs/twin.yaml"))
    data["hal"] = {"backend": "socketcan"}
    data["can"] = {"interface": "virtual", "channel": f"twin-{os.getpid()}", "stale_after_s": 0.5,
                   "open_timeout_s": 2.0}
    cfg = config.build(data)
    emu = BenchEmulator(cfg, lockstep=True)
    assert isinstance(emu.plant.world, DelayedWorld) and isinstance(emu.plant.world.plant, TwinPlant)
    emu.open()
    th = threading.Thread(target=emu.run, kwargs={"duration": 0.3, "idle_exit": 1.0}, daemon=True)
    th.start()
    be = socketcan_backend(cfg)
    be.open()
    be.safe_state()
    n = 1
    be.read(0.0)
    try:
        while be.wait_for_sample(0.5):
            m = be.read(n * 1e-3)
            n += 1
            be.write(2.0, -2.0, n * 1e-3)   # 2 V x flow scale 0.1: well past the dead band and friction
    finally:
        be.close()
        th.join(5)
        emu.close()
    assert emu.summary()["plant_time"] == pytest.approx(0.3)
    assert m.position > 1e-4 and be.stats()["faults"] == 0


def test_volts_to_flow_numbers_of_the_docs():
    """docs/control.md, "Volts to flow": the model's inflow at 10 V into a chamber at phi's root."""
    P = config.DEFAULTS["plant"]
    p_eq = 5.0157e5
    psi = np.polyval(P["psi_plus"], p_eq)
    assert abs(np.polyval(P["phi"], p_eq)) < 1e-6
    assert 10.0 * psi == pytest.approx(0.125, abs=5e-4)                      # kg/s with k = 1
    assert 10.0 * psi / 1.204 * 6e4 == pytest.approx(6227, abs=2)            # Nl/min (ANR)
    assert 0.1 * 10.0 * psi / 1.204 * 6e4 == pytest.approx(623, abs=1)       # with the twin's k = 0.1
    assert config.load(str(ROOT / "configs/twin.yaml"))["plant"]["valve"]["flow_scale"] == 0.1
    assert config.build()["plant"]["valve"]["flow_scale"] == 1.0             # default: today's plant

"""The perturbation actuator (issue 27): its frames, the HAL's load output and input, the
safe state covering both actuators, the twin's load models, the limits at arming.

Real parts: the shipped DBC read by cantools, python-can's ``virtual`` bus between the daemon's
backend and a peer (or the bench emulator), the sim backend over the configured world.
"""
from __future__ import annotations

import itertools
import math
import os
import threading

import can
import cantools
import pytest

from epneu_rt import config
from epneu_rt.errors import ArmingError
from epneu_rt.runtime.load import LoadReference, load_violations
from epneu_rt.runtime.loop import Runtime
from epneu_rt.assemble import build_backend, build_controller
from epneu_rt.sim.emulator import BenchEmulator
from epneu_rt.sim.load import IdealLoad, PidCylinderLoad
from epneu_rt.sim.world import world_from_config
from hal import DEFAULT_DBC, can_codec
from hal.sim import SimBackend
from epneu_rt.assemble import socketcan_backend

LAYOUT = can_codec.load(DEFAULT_DBC)
LOAD_CMD = LAYOUT[can_codec.LOAD_CMD]
LOAD_SENSOR = LAYOUT[can_codec.LOAD_SENSOR]
CMD_P = LAYOUT[can_codec.CMD_P]
SENS = LAYOUT[can_codec.SENSORS]
_channels = itertools.count()


def sim_cfg(kind="pid_cylinder", enabled=True, **over):
    data = {"loop": {"mode": "fast", "duration": 2.0}, "record": {"enabled": False},
            "plant": {"load_actuator": {"kind": kind}}, "load": {"enabled": enabled}}
    return config.build(config.merge(data, over))


# --- the protocol ---------------------------------------------------------------------------
def test_dbc_has_the_load_frames_with_comments():
    db = cantools.database.load_file(DEFAULT_DBC)
    cmd, sensor = db.get_message_by_name("EPNEU_LOAD_CMD"), db.get_message_by_name("EPNEU_LOAD_SENSOR")
    assert [s.name for s in cmd.signals] == ["force", "counter", "sample_counter", "safe"]
    assert [s.name for s in sensor.signals] == ["force", "counter"]
    assert cmd.frame_id == config.defaults()["can"]["ids"]["load_command"]
    assert sensor.frame_id == config.defaults()["can"]["ids"]["load_sensor"]
    assert cmd.comment and sensor.comment
    assert all(s.comment for s in cmd.signals + sensor.signals)
    assert cmd.get_signal_by_name("force").unit == "N"
    # 0.1 N per bit, both ways, clamped at the signal's range
    assert LOAD_CMD.decode(LOAD_CMD.encode(-499.96, 3, 4, 0)) == (pytest.approx(-500.0), 3, 4, 0)
    assert LOAD_SENSOR.decode(LOAD_SENSOR.encode(1e6, 7))[0] == pytest.approx(3276.7)


def test_defaults_keep_a_bench_without_load():
    d = config.defaults()
    assert d["load"]["enabled"] is False
    assert d["plant"]["load_actuator"]["kind"] == "ideal"
    bench = config.load(os.path.join(os.path.dirname(__file__), "..", "configs", "bench.yaml"))
    assert bench["load"]["enabled"] is False


# --- CAN: the load frames both ways, the safe state first ---------------------------------------
def can_cfg(load=True, **can_over):
    section = {"interface": "virtual", "channel": f"load-{os.getpid()}-{next(_channels)}",
               "stale_after_s": 0.5, "open_timeout_s": 0.0, **can_over}
    return config.build({"hal": {"backend": "socketcan"}, "can": section, "load": {"enabled": load}})


def _drain(bus):
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def test_can_load_command_before_the_valves_and_measurement_back():
    cfg = can_cfg()
    ids = cfg["can"]["ids"]
    peer = can.Bus(interface="virtual", channel=cfg["can"]["channel"])
    be = socketcan_backend(cfg)
    try:
        be.open()
        peer.send(can.Message(arbitration_id=ids["sensors"], data=SENS.encode(0.0, 4e5, 3e5, 0), is_extended_id=False))
        assert be.wait_for_sample(1.0)
        m = be.read(0.0)
        assert math.isnan(m.load_force)           # no load frame yet: absent, not a fault
        _drain(peer)
        be.write(0.5, -0.5, 0.001, 321.5)
        frames = _drain(peer)
        order = [f.arbitration_id for f in frames if f.arbitration_id != ids["status"]]
        assert order == [ids["load_command"], ids["command_p"], ids["command_n"]]
        force, counter, echo, safe = LOAD_CMD.decode(frames[0].data)
        assert force == pytest.approx(321.5) and safe == 0 and echo == 0
        assert counter == CMD_P.decode(frames[1].data)[1]      # one counter for the cycle's frames
        # the load node answers: its force comes back in the next measurement
        peer.send(can.Message(arbitration_id=ids["load_sensor"], data=LOAD_SENSOR.encode(318.2, 0),
                              is_extended_id=False))
        peer.send(can.Message(arbitration_id=ids["sensors"], data=SENS.encode(0.0, 4e5, 3e5, 1), is_extended_id=False))
        assert be.wait_for_sample(1.0)
        m = be.read(0.002)
        assert m.load_force == pytest.approx(318.2)
        # the safe state: the load's 0 N (safe flag) goes out first, then both valves
        _drain(peer)
        be.safe_state()
        frames = [f for f in _drain(peer) if f.arbitration_id != ids["status"]]
        assert [f.arbitration_id for f in frames] == [ids["load_command"], ids["command_p"], ids["command_n"]]
        assert LOAD_CMD.decode(frames[0].data)[0] == 0.0 and LOAD_CMD.decode(frames[0].data)[3] == 1
        assert CMD_P.decode(frames[1].data)[3] == 1
        # a non-finite load reference never reaches the bus: safe state, fault
        with pytest.raises(Exception) as ei:
            be.write(0.0, 0.0, 0.003, math.nan)
        assert getattr(ei.value, "kind", None) == "bad_command"
        frames = [f for f in _drain(peer) if f.arbitration_id == ids["load_command"]]
        assert frames and all(LOAD_CMD.decode(f.data)[:1] == (0.0,) for f in frames)
        assert be.stats()["load_frames"] == 1
    finally:
        be.close()
        peer.shutdown()


def test_can_without_load_sends_no_load_frame():
    cfg = can_cfg(load=False)
    ids = cfg["can"]["ids"]
    peer = can.Bus(interface="virtual", channel=cfg["can"]["channel"])
    be = socketcan_backend(cfg)
    try:
        be.open()
        peer.send(can.Message(arbitration_id=ids["sensors"], data=SENS.encode(0.0, 4e5, 3e5, 0), is_extended_id=False))
        assert be.wait_for_sample(1.0)
        m = be.read(0.0)
        be.write(0.5, -0.5, 0.001)
        be.safe_state()
        assert ids["load_command"] not in {f.arbitration_id for f in _drain(peer)}
        assert math.isnan(m.load_force)
    finally:
        be.close()
        peer.shutdown()


# --- the sim backend: the safe state covers both actuators ------------------------------------
class SpiedSim(SimBackend):
    """The real sim backend, its hooks' calls noted in order (what reached the bench when)."""

    def __init__(self, *a, **k):
        SimBackend.__init__(self, *a, **k)
        self.calls = []

    def _write_load(self, force, now):
        self.calls.append(("load", now, force))
        SimBackend._write_load(self, force, now)

    def _write(self, u_P, u_N, now):
        self.calls.append(("valves", now, u_P, u_N))
        SimBackend._write(self, u_P, u_N, now)

    def _safe_state(self):
        self.calls.append(("safe", None))
        SimBackend._safe_state(self)


def run_loop(cfg):
    backend = SpiedSim(world_from_config(cfg), 1.0 / cfg["loop"]["rate_hz"])
    rt = Runtime(cfg, backend, build_controller(cfg))
    rt.arm()
    rt.run()
    return rt, backend


def test_sim_fault_drives_the_load_to_zero_in_the_same_cycle():
    # a NaN position at t = 1 s: the supervisor latches, the cycle writes u = 0 and 0 N
    cfg = sim_cfg(sim={"faults": [{"kind": "nan", "start": 1.0, "duration": 0.5}]})
    rt, be = run_loop(cfg)
    t_fault = rt.sup.fault[0]
    assert rt.sup.fault[1] == "non_finite" and t_fault == pytest.approx(1.0, abs=2e-3)
    loads = [(c[1], c[2]) for c in be.calls if c[0] == "load"]
    before = [f for t, f in loads if t < t_fault - 1e-9]
    after = [f for t, f in loads if t >= t_fault - 1e-9]
    ref = LoadReference(cfg["disturbance"])
    assert before[-1] == pytest.approx(ref.force(t_fault - 1e-3))      # it was pushing ~240 N
    assert abs(before[-1]) > 200.0
    assert after and all(f == 0.0 for f in after)          # from the fault's own cycle on: 0 N
    # the safe state came before the fault cycle's write, and it zeroed the load as well
    i_safe = next(i for i, c in enumerate(be.calls) if c[0] == "safe" and i > len(before) * 2)
    assert be.calls[i_safe + 1] == ("load", pytest.approx(t_fault), 0.0)
    inner = be.world
    while hasattr(inner, "world"):
        inner = inner.world
    assert inner.load_ref == 0.0
    # and the model's force decays towards 0 N after it (the vendor PID tracks 0 N)
    assert abs(inner.load.force) < 0.2 * abs(before[-1])


def test_sim_stop_ends_with_the_load_at_zero():
    # the ideal load commanded (the paper's gains hold on the idealised plant): a clean stop
    cfg = sim_cfg(kind="ideal")
    rt, be = run_loop(cfg)
    assert rt.sup.fault is None and rt.stop_reason == "duration"
    assert abs(be.calls[-2][2]) > 100.0 or be.calls[-2][0] != "load"   # it was pushing at the end
    assert be.calls[-1] == ("safe", None)
    assert be._f_load == 0.0 and be._u == 0.0


def test_load_disabled_commands_nothing():
    cfg = sim_cfg(kind="ideal", enabled=False)
    rt, be = run_loop(cfg)
    assert {c[2] for c in be.calls if c[0] == "load"} == {0.0}


# --- the twin's load models ---------------------------------------------------------------------
def test_pid_cylinder_lags_and_misses_its_reference():
    section = config.defaults()["plant"]["load_actuator"]
    pid = PidCylinderLoad(section, 4)
    T = 1e-3
    errs = []
    for k in range(10000):
        ref = 500.0 * math.sin(0.5 * k * T)
        v = 0.04 * math.cos(k * T)              # the carriage following 0.04 sin t
        f = pid.step(T, ref, v)
        if k > 2000:
            errs.append(f - 500.0 * math.sin(0.5 * (k + 1) * T))
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    assert 1.0 < rms < 50.0              # it follows, but not exactly (the carriage's motion pushes it off)
    ideal = IdealLoad()
    assert ideal.step(T, 123.0, 0.5) == 123.0


def test_pid_cylinder_adds_rod_mass_and_seal_friction():
    plant = world_from_config(sim_cfg()).plant
    base = world_from_config(sim_cfg(kind="ideal", enabled=False)).plant
    la = config.defaults()["plant"]["load_actuator"]
    assert plant.M == pytest.approx(base.model.M + la["rod_mass"])
    assert plant.Fc == pytest.approx(la["seal_friction"])


def test_ideal_disabled_is_the_idealised_plant():
    # plant.load_actuator ideal and load disabled: the exact disturbance, today's fast-path Plant
    from epneu_rt.sim.plant import Plant, TwinPlant
    world = world_from_config(sim_cfg(kind="ideal", enabled=False))
    assert type(world.plant) is Plant and world.load is None
    assert world.plant.disturbance.force(1.0) == pytest.approx(500.0 * math.sin(0.5))


# --- arming: the load's limits --------------------------------------------------------------------
def test_limits_refuse_at_arming_naming_the_key():
    from epneu_rt import arming
    cfg = sim_cfg(load={"enabled": True, "max_force": 400.0})
    bad = load_violations(cfg)
    assert len(bad) == 1 and bad[0].startswith("load.max_force")
    with pytest.raises(ArmingError, match=r"load\.max_force") as ei:
        arming.check_feasible(cfg, (0.0, 0.0, 5e5, 5e5))
    assert "\n" not in str(ei.value)
    cfg = sim_cfg(load={"enabled": True, "max_rate": 100.0})
    assert load_violations(cfg)[0].startswith("load.max_rate")
    cfg = sim_cfg(disturbance=[{"kind": "step", "amplitude": 150.0, "at": 4.0}])
    assert load_violations(cfg)[0].startswith("load.max_rate")      # 150 N in 1 ms: 150 kN/s
    assert load_violations(sim_cfg()) == []
    assert load_violations(sim_cfg(enabled=False, load={"max_force": 1.0})) == []


# --- the emulator plays the load node --------------------------------------------------------------
def test_emulator_applies_the_commanded_load_and_sends_it_back():
    cfg = can_cfg(open_timeout_s=2.0, status_period_s=0.005)
    cfg = config.replace(cfg, {"plant": {"load_actuator": {"kind": "pid_cylinder"}}})
    emu = BenchEmulator(cfg, lockstep=True)
    emu.open()
    th = threading.Thread(target=emu.run, kwargs={"duration": 0.4, "idle_exit": 1.0}, daemon=True)
    th.start()
    be = socketcan_backend(cfg)
    be.open()
    be.safe_state()
    forces = [be.read(0.0).load_force]
    try:
        k = 0
        while be.wait_for_sample(0.5):
            k += 1
            m = be.read(k * 1e-3)
            forces.append(m.load_force)
            if k == 300:
                be.safe_state()          # a fault: the load node gets 0 N with the safe flag
            be.write(0.0, 0.0, k * 1e-3, 200.0 if k < 300 else 0.0)
    finally:
        be.close()
        th.join(5)
        emu.close()
    es = emu.summary()
    assert es["load_command_frames"] >= 399 and es["load_sensor_frames"] >= 400
    assert es["load_max_abs_ref"] == pytest.approx(200.0)
    assert es["last_load_ref"] == 0.0 and es["load_safe_commands"] >= 1   # the safe state reached the node
    assert be.stats()["load_frames"] >= 400
    assert all(math.isfinite(f) for f in forces[1:])
    assert 20.0 < forces[300] < 260.0           # the vendor PID on its way to 200 N
    assert abs(forces[-1]) < 0.5 * forces[300]  # and back towards 0 N after the safe state

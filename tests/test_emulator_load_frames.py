"""The emulator's load node and the daemon's cycle: each cycle reads the force of its own sample
(issue 27, the HIL's "3999 load frames for 4000 cycles").

The HIL with the force cascade read 3999 load measurement frames in 4000 cycles, and its log's
measured force was one sample late: the emulator sent sample k's load frame right AFTER its
sensor frame, the daemon's trigger, so a daemon quicker than the emulator's second send (under
the VM's emulation, every cycle: candump shows the commands answering sample k on the wire
before sample k's load frame) read sample k-1's force in cycle k, and the last cycle's load
frame came after the last read. And the emulator resent only the sensor frame while it waited
for an answer, so after an arming longer than ``can.stale_after_s`` the first cycles' force was
stale (NaN, ``load_stale_reads`` 2 in that run).

Real parts: python-can's ``virtual`` bus, the emulator (:class:`BenchEmulator`, the sim plant
with the ``pid_cylinder`` load model) and the daemon's :class:`SocketCanBackend`, driven step by
step in one thread so that the order of events is the test's, not the scheduler's.
"""
from __future__ import annotations

import itertools
import math
import os
import time

import can
import pytest

from epneu_rt import config
from epneu_rt.assemble import socketcan_backend
from epneu_rt.sim.emulator import BenchEmulator
from hal import DEFAULT_DBC, can_codec

LAYOUT = can_codec.load(DEFAULT_DBC)
LOAD_SENSOR = LAYOUT[can_codec.LOAD_SENSOR]
SENS = LAYOUT[can_codec.SENSORS]
CMD_P, CMD_N, LOAD_CMD = LAYOUT[can_codec.CMD_P], LAYOUT[can_codec.CMD_N], LAYOUT[can_codec.LOAD_CMD]
_channels = itertools.count()

STALE_S = 0.5           # can.stale_after_s here: generous, the steps between two reads are few calls


def _cfg(**can_over):
    section = {"interface": "virtual", "channel": f"emuload-{os.getpid()}-{next(_channels)}",
               "stale_after_s": STALE_S, "open_timeout_s": 0.0, **can_over}
    return config.build({"hal": {"backend": "socketcan"}, "can": section, "load": {"enabled": True},
                         "plant": {"load_actuator": {"kind": "pid_cylinder"}}})


def _drain(bus):
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def _answer(peer, ids, k, u=0.0, force=0.0, counter=1):
    """A command set answering sample k, as the daemon sends it: load, P, N."""
    for fid, codec, v in ((ids["load_command"], LOAD_CMD, force), (ids["command_p"], CMD_P, u),
                          (ids["command_n"], CMD_N, -u)):
        peer.send(can.Message(arbitration_id=fid, data=codec.encode(v, counter & 0xFF, k & 0xFF, 0),
                              is_extended_id=False))


def test_the_load_frame_of_sample_k_goes_out_before_its_sensor_frame():
    """Sample k's load frame precedes its sensor frame on the wire (the trigger comes last), in
    the first send, after each answer and in every retransmission; each carries the force the
    load model applies at sample k, with sample k's counter."""
    cfg = _cfg()
    ids = cfg["can"]["ids"]
    peer = can.Bus(interface="virtual", channel=cfg["can"]["channel"])
    emu = BenchEmulator(cfg, lockstep=True, resend_s=10.0)
    emu.open()
    try:
        emu.send_sample()
        seen = []
        for k in range(60):
            frames = _drain(peer)
            assert [f.arbitration_id for f in frames] == [ids["load_sensor"], ids["sensors"]], (k, frames)
            force, counter = LOAD_SENSOR.decode(frames[0].data)
            assert counter == SENS.decode(frames[1].data)[3] == k & 0xFF
            assert force == LOAD_SENSOR.decode(LOAD_SENSOR.encode(emu.m.load_force, 0))[0]
            seen.append(force)
            if k == 30:       # waiting for the answer: both frames again, the same bytes, load first
                emu.resend()
                again = _drain(peer)
                assert [(f.arbitration_id, bytes(f.data)) for f in again] == \
                       [(f.arbitration_id, bytes(f.data)) for f in frames]
            _answer(peer, ids, k, force=300.0, counter=k + 1)
            assert emu.step_lockstep(1.0)
        assert emu.stats["load_resends"] == 1 and emu.stats["resends"] == 1
        assert seen[0] == 0.0 and 0.0 < seen[-1] < 300.0     # the vendor PID on its way to 300 N
    finally:
        emu.close()
        peer.shutdown()


def test_each_cycle_reads_its_own_samples_force_even_after_a_long_arming():
    """The daemon's backend against the emulator, in the order the HIL's start-up took: the
    emulator runs first (sample 0 sent before the daemon's socket exists), the daemon's opening
    safe frames answer sample 0, its arming lasts longer than ``can.stale_after_s`` while the
    emulator retransmits sample 1. Every cycle then reads the force of the very sample it
    answers (the emulator's load frame with that sample's counter), none is stale, and the
    daemon reads one load frame per cycle at least, the last cycle's included."""
    cfg = _cfg()
    emu = BenchEmulator(cfg, lockstep=True, resend_s=10.0)
    emu.open()
    be = socketcan_backend(cfg)
    try:
        emu.send_sample()                   # sample 0: nobody listens yet
        be.open()                           # its safe frames echo counter 0: they answer sample 0
        emu.resend()                        # sample 0 again; the daemon now hears it
        be.safe_state()
        m0 = be.read(0.0)                   # the arming read: sample 0
        assert m0.seq == 1
        assert emu.step_lockstep(1.0) and emu.k == 1    # the opening's safe pair answered sample 0
        time.sleep(2.5 * STALE_S)           # the prediction, the recorder's start ...
        emu.resend()                        # ... while the emulator waits, resending sample 1
        assert be.sync(1.0)
        cycles, n = 0, 200
        for k in range(1, n + 1):
            assert be.wait_for_sample(1.0)
            m = be.read(k * 1e-3)
            # the force of the sample this cycle reads (emu.m: the emulator's sample k), as the
            # load frame carries it (the DBC's 0.1 N step)
            want = LOAD_SENSOR.decode(LOAD_SENSOR.encode(emu.m.load_force, 0))[0]
            assert math.isfinite(m.load_force), (k, be.stats()["load_stale_reads"])
            assert m.load_force == pytest.approx(want, abs=1e-9), k
            be.write(0.2, -0.2, k * 1e-3, 400.0)
            cycles += 1
            if k < n:
                assert emu.step_lockstep(1.0) and emu.k == k + 1
        st = be.stats()
        assert st["load_stale_reads"] == 0
        assert st["load_frames"] >= cycles
        assert st["load_counter_jumps"] == 0
    finally:
        be.close()
        emu.close()


def test_the_emulator_plays_the_sims_load_actuator():
    """configs/sim.yaml with the load model (configs/twin-load.yaml: ``pid_cylinder``): the
    emulator's load frames carry the force the sim backend's plant achieves for the same
    commands (the valves' and the load's reference, each held from the sample it answers on),
    and its sensor frames the same positions: the HIL's load is the sim's, lag and miss included."""
    from epneu_rt.sim.world import world_from_config
    from hal.sim import SimBackend

    root = os.path.join(os.path.dirname(__file__), "..", "configs")
    channel = f"emuload-{os.getpid()}-{next(_channels)}"
    cfg = config.load([os.path.join(root, f) for f in ("sim.yaml", "twin-load.yaml")],
                      ["hal.backend=socketcan", "can.interface=virtual", f"can.channel={channel}"])
    assert cfg["plant"]["load_actuator"]["kind"] == "pid_cylinder" and cfg["load"]["enabled"]
    ids = cfg["can"]["ids"]
    dt = 1.0 / cfg["loop"]["rate_hz"]
    sim = SimBackend(world_from_config(cfg), dt)
    sim.open()
    m = sim.read(0.0)
    peer = can.Bus(interface="virtual", channel=channel)
    emu = BenchEmulator(cfg, lockstep=True, resend_s=10.0)
    emu.open()
    forces, refs = [], []
    try:
        emu.send_sample()
        for k in range(400):
            frames = {f.arbitration_id: f for f in _drain(peer)}
            f_emu = LOAD_SENSOR.decode(frames[ids["load_sensor"]].data)[0]
            y_emu = SENS.decode(frames[ids["sensors"]].data)[0]
            # the sim's values through the frame's codec (the DBC's 0.1 N and 0.1 um steps)
            assert f_emu == LOAD_SENSOR.decode(LOAD_SENSOR.encode(m.load_force, 0))[0], k
            assert y_emu == SENS.decode(SENS.encode(m.position, m.p_P, m.p_N, 0))[0], k
            forces.append(m.load_force)
            u, f_ref = 0.3 * math.sin(20.0 * k * dt), 500.0 * math.sin(0.5 * k * dt) + (200.0 if k >= 100 else 0.0)
            refs.append(f_ref)
            _answer(peer, ids, k, u=u, force=f_ref, counter=k + 1)
            assert emu.step_lockstep(1.0)
            # the sim gets the commands as the frames carry them (the DBC's 1 mV and 0.1 N steps)
            u_q = CMD_P.decode(CMD_P.encode(u, 0, 0, 0))[0]
            f_q = LOAD_CMD.decode(LOAD_CMD.encode(f_ref, 0, 0, 0))[0]
            sim.write(u_q, -u_q, k * dt, f_q)
            m = sim.read((k + 1) * dt)
    finally:
        emu.close()
        sim.close()
        peer.shutdown()
    # the vendor PID lags its reference's 200 N step (not the exact force of an ideal load)
    assert forces[110] < refs[110] - 20.0

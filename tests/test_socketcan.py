"""The ``socketcan`` backend on python-can's ``virtual`` bus: every fault class and its reaction.

A "peer" VirtualBus on the same channel plays the sensor node and the
servo-distributors by hand; the closed-loop tests use the bench emulator.
No kernel CAN is needed (the HIL script covers real vcan0).
"""
from __future__ import annotations

import errno
import itertools
import math
import os
import threading
import time

import can
import cantools
import pytest

import hal
from epneu_rt import config
from epneu_rt.sim.emulator import BenchEmulator
from hal import can_codec
from hal.base import HalConfigError, HalOperationError
from epneu_rt.assemble import socketcan_backend
from hal.socketcan import CAN_ERR_BUSOFF, CAN_ERR_CRTL, SocketCanBackend

DBC = os.path.join(os.path.dirname(__file__), "..", "hal", "epneu.dbc")
LAYOUT = can_codec.load(DBC)
SENS = LAYOUT[can_codec.SENSORS]
CMD_P = LAYOUT[can_codec.CMD_P]
STATUS = LAYOUT[can_codec.STATUS]
_channels = itertools.count()


def make_cfg(**can_over):
    """A validated config on a fresh virtual channel."""
    section = {"interface": "virtual", "channel": f"test-{os.getpid()}-{next(_channels)}",
               "stale_after_s": 0.5, **can_over}
    return config.build({"hal": {"backend": "socketcan"}, "can": section})


class Peer:
    """The other end of the bus, driven by the test."""

    def __init__(self, cfg, **kw):
        self.bus = can.Bus(interface="virtual", channel=cfg["can"]["channel"], **kw)
        self.counter = 0
        self.id = cfg["can"]["ids"]["sensors"]

    def sensor(self, position=0.01, p_P=4.0e5, p_N=3.0e5, counter=None, data=None):
        if counter is None:
            counter = self.counter
            self.counter = (self.counter + 1) & 0xFF
        data = data if data is not None else SENS.encode(position, p_P, p_N, counter)
        self.bus.send(can.Message(arbitration_id=self.id, data=data, is_extended_id=False))
        return data

    def raw(self, **kw):
        self.bus.send(can.Message(**kw))

    def received(self):
        out = []
        while (m := self.bus.recv(0.0)) is not None:
            out.append(m)
        return out

    def close(self):
        self.bus.shutdown()


@pytest.fixture
def rig():
    """(backend, peer) opened without waiting for a first sample; one sample delivered."""
    made = []

    def build(**can_over):
        can_over.setdefault("open_timeout_s", 0.0)
        cfg = make_cfg(**can_over)
        peer = Peer(cfg)
        be = socketcan_backend(cfg)
        be.open()
        made.append((be, peer))
        peer.sensor()
        assert be.wait_for_sample(1.0)
        be.read(0.0)
        return be, peer

    yield build
    for be, peer in made:
        be.close()
        peer.close()


# --- construction and registry -------------------------------------------------------
def test_registry_and_config_errors():
    assert hal.backend_class("socketcan") is SocketCanBackend
    cfg = make_cfg()
    cfg = config.replace(cfg, {"can": {"ids": {"status": cfg["can"]["ids"]["sensors"]}}})
    with pytest.raises(HalConfigError, match="must differ"):
        socketcan_backend(cfg)
    cfg = make_cfg(interface="no_such_interface")
    with pytest.raises(HalConfigError, match="no_such_interface"):
        socketcan_backend(cfg).open()
    cfg = make_cfg(dbc="missing.dbc")
    with pytest.raises(ValueError, match="cannot load DBC"):
        socketcan_backend(cfg)


def test_open_waits_for_first_sample_and_sends_safe_commands():
    cfg = make_cfg(open_timeout_s=2.0)
    peer = Peer(cfg)
    be = socketcan_backend(cfg)
    timer = threading.Timer(0.1, peer.sensor, kwargs={"position": 0.02})
    timer.start()
    try:
        be.open()
        m = be.read(5.0)
        assert m.seq == 1 and m.position == pytest.approx(0.02) and m.t <= 5.0
        frames = peer.received()
        cmds = [CMD_P.decode(f.data) for f in frames if f.arbitration_id == cfg["can"]["ids"]["command_p"]]
        assert cmds and cmds[0][0] == 0.0 and cmds[0][3] == 1  # 0 V with the safe flag
    finally:
        timer.cancel()
        be.close()
        peer.close()


def test_open_fails_without_sensor_frames():
    cfg = make_cfg(open_timeout_s=0.2)
    be = socketcan_backend(cfg)
    t0 = time.monotonic()
    with pytest.raises(HalOperationError) as ei:
        be.open()
    assert ei.value.kind == "no_sensor" and time.monotonic() - t0 < 10.0   # bounded (generous: load)
    assert be.bus is None
    be.close()  # idempotent after a failed open


# --- normal operation ----------------------------------------------------------------------
def test_read_write_frames(rig):
    be, peer = rig()
    peer.sensor(position=-0.0312345, p_P=5.1e5, p_N=2.2e5)
    assert be.wait_for_sample(1.0)
    m = be.read(1.0)
    assert m.seq == 2 and m.position == pytest.approx(-0.0312345, abs=1e-7)
    assert m.p_P == pytest.approx(5.1e5, abs=10) and m.p_N == pytest.approx(2.2e5, abs=10)
    assert math.isnan(m.velocity)
    peer.received()
    be.write(3.25, -3.25, 1.0)
    frames = peer.received()
    ids = cfg_ids(be)
    p = [CMD_P.decode(f.data) for f in frames if f.arbitration_id == ids["command_p"]]
    n = [LAYOUT[can_codec.CMD_N].decode(f.data) for f in frames if f.arbitration_id == ids["command_n"]]
    assert p[-1][0] == pytest.approx(3.25) and n[-1][0] == pytest.approx(-3.25)
    assert p[-1][2] == 1 and p[-1][3] == 0      # echoes the counter of the sample read; not safe
    assert p[-1][1] == n[-1][1]                 # one command counter for the pair
    be.write(20.0, -20.0, 1.001)                # clamped to the DBC's +-10 V, never wrapped
    p = [CMD_P.decode(f.data) for f in peer.received() if f.arbitration_id == ids["command_p"]]
    assert p[-1][0] == pytest.approx(10.0)
    assert be.stats()["faults"] == 0


def cfg_ids(be):
    return {"command_p": be.id_cmd_p, "command_n": be.id_cmd_n, "sensors": be.id_sensors, "status": be.id_status}


def test_wait_for_sample(rig):
    be, peer = rig()
    t0 = time.monotonic()
    assert not be.wait_for_sample(0.05)
    assert 0.04 < time.monotonic() - t0 < 5.0     # it waited, and returned (generous bound: load)
    threading.Timer(0.05, peer.sensor).start()
    assert be.wait_for_sample(2.0)
    assert be.wait_for_sample(0.0)          # still unread
    be.read(0.0)
    assert not be.wait_for_sample(0.0)


def test_status_heartbeat_decodes_with_cantools(rig):
    be, peer = rig(status_period_s=0.0001)
    db = cantools.database.load_file(DBC)
    peer.received()
    for i in range(3):
        be.write(0.0, 0.0, i * 1e-3)
        time.sleep(0.001)
    st = [db.decode_message(f.arbitration_id, f.data) for f in peer.received() if f.arbitration_id == be.id_status]
    assert len(st) == 3
    assert str(st[-1]["state"]) == "RUNNING" and str(st[-1]["fault"]) == "NONE"
    assert [s["counter"] for s in st] == sorted(s["counter"] for s in st)


# --- foreign frames -------------------------------------------------------------------------
def test_foreign_ids_are_ignored_and_counted(rig):
    be, peer = rig()
    before = be.read(0.0)
    peer.raw(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
    peer.raw(arbitration_id=be.id_sensors, data=SENS.encode(0.05, 1e5, 1e5, 9), is_extended_id=True)
    peer.raw(arbitration_id=be.id_sensors, is_remote_frame=True, dlc=8, is_extended_id=False)
    peer.raw(arbitration_id=be.id_cmd_p, data=CMD_P.encode(5.0, 0, 0, 0), is_extended_id=False)
    m = be.read(0.001)
    st = be.stats()
    assert st["foreign_ids"] == 4 and st["command_conflicts"] == 1
    assert m.seq == before.seq and m.position == before.position
    assert st["faults"] == 0 and st["bad_length"] == 0


def test_own_frames_looped_back_are_not_conflicts():
    """receive_own_messages (and udp_multicast, which always loops back): own frames are told apart."""
    cfg = make_cfg(open_timeout_s=0.0, receive_own_messages=True, status_period_s=0.0)
    peer = Peer(cfg)
    be = socketcan_backend(cfg)
    be.open()
    try:
        peer.sensor()
        be.wait_for_sample(1.0)
        be.read(0.0)
        be.write(1.0, -1.0, 0.0)
        be.read(0.001)
        st = be.stats()
        assert st["own_frames"] >= 2 and st["command_conflicts"] == 0 and st["foreign_ids"] == 0
    finally:
        be.close()
        peer.close()


# --- bad frames -------------------------------------------------------------------------------
def test_wrong_length_counted_then_fault_above_rate(rig):
    be, peer = rig(max_bad_frames_per_s=10.0)
    good = be.read(0.0)
    peer.sensor(data=b"\x00\x01\x02")  # malformed: 3 bytes
    m = be.read(0.001)
    assert be.stats()["bad_length"] == 1 and m.seq == good.seq
    for _ in range(10):                 # 11 within one second: above 10/s
        peer.sensor(data=b"\x00" * 7)
    with pytest.raises(HalOperationError) as ei:
        be.read(0.002)
    assert ei.value.kind == "bad_frames" and "11 bad sensor frames" in str(ei.value)
    assert be.stats()["bad_length"] == 11


def test_counter_jumps_counted_then_fault_above_rate(rig):
    be, peer = rig(max_bad_frames_per_s=3.0)
    seq0 = be.read(0.0).seq
    peer.sensor(counter=5)              # expected 1: samples 1..4 lost
    m = be.read(0.001)
    st = be.stats()
    assert st["counter_jumps"] == 1 and st["lost_samples"] == 4 and m.seq == seq0 + 5
    assert st["faults"] == 0
    for c in (9, 13, 17):
        peer.sensor(counter=c)
    with pytest.raises(HalOperationError) as ei:
        be.read(0.002)
    assert ei.value.kind == "bad_frames" and "jumped" in str(ei.value)


def test_counter_wraps_without_counting(rig, monkeypatch):
    be, peer = rig()
    monkeypatch.setattr("hal.socketcan.MAX_DRAIN", 256)
    for i in range(600):
        peer.sensor()
        if i % 100 == 99:
            m = be.read(0.0)
    assert m.seq == 601 and be.stats()["counter_jumps"] == 0
    for _ in range(300):               # a backlog is drained at most 256 frames per read
        peer.sensor()
    assert be.read(0.0).seq == 601 + 256 and be.stats()["drain_limit_hits"] == 1
    assert be.read(0.0).seq == 901


def test_duplicates_are_ignored_changed_repeat_is_bad(rig):
    be, peer = rig()
    data = peer.sensor(position=0.03)
    seq = be.read(0.0).seq
    peer.sensor(data=data)             # exact retransmission
    m = be.read(0.001)
    st = be.stats()
    assert st["duplicate_samples"] == 1 and st["counter_jumps"] == 0 and m.seq == seq
    assert not be.wait_for_sample(0.0)
    peer.sensor(position=0.04, counter=data[-1])   # same counter, other payload
    be.read(0.002)
    assert be.stats()["counter_jumps"] == 1


def test_max_bad_frames_zero_faults_at_first(rig):
    be, peer = rig(max_bad_frames_per_s=0.0)
    peer.sensor(data=b"\x01")
    with pytest.raises(HalOperationError) as ei:
        be.read(0.0)
    assert ei.value.kind == "bad_frames"


# --- staleness -------------------------------------------------------------------------------
def test_stale_from_frame_timestamps(rig):
    be, peer = rig(stale_after_s=0.05)
    peer.sensor()
    be.read(0.0)
    time.sleep(0.08)
    with pytest.raises(HalOperationError) as ei:
        be.read(0.08)
    assert ei.value.kind == "stale" and "ms old" in str(ei.value)
    assert be.stats()["stale_reads"] == 1
    peer.sensor()
    m = be.read(0.09)                   # recovers with a fresh frame
    assert m.seq == 3
    # Measurement.t: the first read's now - age, then one period per sample
    assert m.t == pytest.approx(be._t_anchor + 2 * 1e-3)


# --- transmit failures ----------------------------------------------------------------------------
def _enobufs(*_a, **_k):
    raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)


def test_tx_queue_full_counted_then_fault_after_streak(rig, monkeypatch):
    be, peer = rig(max_tx_failures=3)
    real_send = be.bus.send
    monkeypatch.setattr(be.bus, "send", _enobufs)
    be.write(1.0, -1.0, 0.0)           # 1st and 2nd in a row: counted, no fault
    be.write(1.0, -1.0, 0.001)
    monkeypatch.setattr(be.bus, "send", real_send)
    be.write(1.0, -1.0, 0.002)         # a good write resets the streak
    monkeypatch.setattr(be.bus, "send", _enobufs)
    be.write(1.0, -1.0, 0.003)
    be.write(1.0, -1.0, 0.004)
    with pytest.raises(HalOperationError) as ei:
        be.write(1.0, -1.0, 0.005)     # 3rd in a row
    assert ei.value.kind == "tx_queue_full"
    st = be.stats()
    assert st["tx_queue_full"] >= 10 and st["tx_streak_max"] == 3 and st["tx_errors"] == 0
    be.safe_state()                    # must not raise although every send fails
    monkeypatch.setattr(be.bus, "send", real_send)


def test_tx_queue_full_on_a_real_full_virtual_queue():
    cfg = make_cfg(open_timeout_s=0.0, max_tx_failures=2, status_period_s=0.0)
    be = socketcan_backend(cfg)
    be.open()
    # a receiver whose queue holds 2 frames and never reads: the bus cannot deliver
    peer = Peer(cfg, rx_queue_size=2)
    try:
        peer.sensor()
        be.wait_for_sample(1.0)
        be.read(0.0)
        be.write(0.5, -0.5, 0.0)       # fills the peer's queue (2 frames)
        be.write(0.5, -0.5, 0.001)     # 1st failing write
        with pytest.raises(HalOperationError) as ei:
            be.write(0.5, -0.5, 0.002)
        assert ei.value.kind == "tx_queue_full" and be.stats()["tx_queue_full"] >= 2
    finally:
        be.close()
        peer.close()


def test_other_tx_error_faults_at_once(rig, monkeypatch):
    be, peer = rig(max_tx_failures=100)

    def down(*_a, **_k):
        raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)

    monkeypatch.setattr(be.bus, "send", down)
    with pytest.raises(HalOperationError) as ei:
        be.write(1.0, -1.0, 0.0)
    assert ei.value.kind == "tx_error" and be.stats()["tx_errors"] == 2


def test_non_finite_command_goes_safe(rig):
    be, peer = rig()
    peer.received()
    with pytest.raises(HalOperationError) as ei:
        be.write(math.nan, 0.0, 0.0)
    assert ei.value.kind == "bad_command"
    p = [CMD_P.decode(f.data) for f in peer.received() if f.arbitration_id == be.id_cmd_p]
    assert p and p[-1][0] == 0.0 and p[-1][3] == 1


# --- error frames ---------------------------------------------------------------------------------
def test_bus_off_faults_and_safe_state_reports_it(rig):
    be, peer = rig(status_period_s=0.0)
    peer.raw(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8))
    with pytest.raises(HalOperationError) as ei:
        be.read(0.0)
    assert ei.value.kind == "bus_off" and be.stats()["bus_off"] == 1
    assert be.fault_kind == "bus_off"
    peer.received()
    be.safe_state()
    be.safe_state()                     # idempotent
    frames = peer.received()
    p = [CMD_P.decode(f.data) for f in frames if f.arbitration_id == be.id_cmd_p]
    st = [STATUS.decode_dict(f.data) for f in frames if f.arbitration_id == be.id_status]
    assert p[-1][0] == 0.0 and p[-1][3] == 1
    assert st[-1]["state"] == can_codec.STATE_FAULTED and st[-1]["fault"] == can_codec.FAULT_CODES["bus_off"]
    be.write(0.0, 0.0, 0.01)            # the loop holds the safe value: the flag stays
    p = [CMD_P.decode(f.data) for f in peer.received() if f.arbitration_id == be.id_cmd_p]
    assert p[-1][3] == 1


def test_safe_state_then_commands_leave_it(rig):
    """The loop calls safe_state() when arming; the first real command leaves the safe state."""
    be, peer = rig(status_period_s=10.0)
    be.safe_state()
    peer.received()
    be.write(0.0, 0.0, 0.0)
    be.write(1.5, -1.5, 0.001)
    frames = peer.received()
    p = [CMD_P.decode(f.data) for f in frames if f.arbitration_id == be.id_cmd_p]
    st = [STATUS.decode_dict(f.data) for f in frames if f.arbitration_id == be.id_status]
    assert [x[3] for x in p] == [1, 0]
    assert st and st[-1]["state"] == can_codec.STATE_RUNNING   # sent at once on the change


def test_error_frame_faults(rig):
    be, peer = rig()
    peer.raw(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0]))
    assert be.wait_for_sample(1.0)      # wakes the loop so that read() can raise
    with pytest.raises(HalOperationError) as ei:
        be.read(0.0)
    assert ei.value.kind == "can_error" and "controller" in str(ei.value)
    assert be.stats()["error_frames"] == 1
    m = be.read(0.001)                  # the fault is raised once; the sample is still there
    assert m.seq == 1


def test_bus_off_beats_other_faults_in_one_drain(rig):
    be, peer = rig(max_bad_frames_per_s=0.0)
    peer.sensor(data=b"\x01")
    peer.raw(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8))
    with pytest.raises(HalOperationError) as ei:
        be.read(0.0)
    assert ei.value.kind == "bus_off"


def test_receive_error_is_a_fault_not_a_crash(rig, monkeypatch):
    be, peer = rig()

    def broken(*_a, **_k):
        raise can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)

    monkeypatch.setattr(be.bus, "recv", broken)
    with pytest.raises(HalOperationError) as ei:
        be.read(0.0)
    assert ei.value.kind == "rx_error"
    assert be.wait_for_sample(0.01) in (True, False)  # still callable
    monkeypatch.undo()


# --- kernel filters ---------------------------------------------------------------------------------
def test_kernel_filters_requested_on_socketcan(monkeypatch):
    cfg = make_cfg(open_timeout_s=0.0)
    chan = cfg["can"]["channel"]
    cfg = config.replace(cfg, {"can": {"interface": "socketcan"}})
    seen = {}
    real_bus = can.Bus

    def fake_bus(interface, channel, **kw):
        bus = real_bus(interface="virtual", channel=chan)
        real = bus.set_filters
        bus.set_filters = lambda f: (seen.setdefault("filters", f), real(None))
        return bus

    monkeypatch.setattr(can, "Bus", fake_bus)
    be = socketcan_backend(cfg)
    be.open()
    be.close()
    ids = cfg["can"]["ids"]
    assert {(f["can_id"], f["can_mask"], f["extended"]) for f in seen["filters"]} == {
        (ids["sensors"], 0x7FF, False), (ids["command_p"], 0x7FF, False), (ids["command_n"], 0x7FF, False)}


# --- with the emulator ---------------------------------------------------------------------------------
class StandInPlant:
    """A first-order 'plant' to test the emulator's frame handling alone."""

    def open(self):
        self.y, self.t, self.seq, self.u = 0.0, 0.0, 0, 0.0

    def read(self, now):
        from hal.base import Measurement
        self.y += (now - self.t) * self.u * 1e-3
        self.t = now
        self.seq += 1
        return Measurement(now, self.seq, self.y, 4e5, 3e5)

    def write(self, u_P, u_N, now):
        self.u = 0.5 * (u_P - u_N)

    def close(self):
        pass


@pytest.mark.parametrize("plant", ["stand_in", "sim"])
def test_lockstep_with_emulator(plant):
    cfg = make_cfg(open_timeout_s=2.0, status_period_s=0.005)
    emu = BenchEmulator(cfg, lockstep=True, plant=StandInPlant() if plant == "stand_in" else None)
    emu.open()
    th = threading.Thread(target=emu.run, kwargs={"duration": 0.5, "idle_exit": 1.0}, daemon=True)
    th.start()
    be = socketcan_backend(cfg)
    be.open()
    be.safe_state()       # as the loop arms: safe state, one read, then cycles on samples
    seqs = [be.read(0.0).seq]
    try:
        while be.wait_for_sample(0.5):
            m = be.read(len(seqs) * 1e-3)
            seqs.append(m.seq)
            be.write(1.0, -1.0, len(seqs) * 1e-3)
    finally:
        be.close()
        th.join(5)
        emu.close()
    st, es = be.stats(), emu.summary()
    assert st["faults"] == 0 and st["counter_jumps"] == 0 and st["bad_length"] == 0
    assert es["plant_time"] == pytest.approx(0.5)
    assert es["command_pairs"] >= 499 and es["bad_commands"] == 0
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs) and seqs[-1] >= 500
    assert es["status_frames"] > 0 and es["last_status"]["state"] == can_codec.STATE_RUNNING
    if plant == "stand_in":
        assert m.position == pytest.approx((seqs[-1] - 1) * 1e-3 * 1e-3, abs=2e-6)


def test_free_running_emulator_and_timer_reads():
    cfg = make_cfg(open_timeout_s=2.0, stale_after_s=0.05)
    emu = BenchEmulator(cfg, lockstep=False, plant=StandInPlant())
    emu.open()
    stop = []
    th = threading.Thread(target=emu.run, kwargs={"stop": lambda: bool(stop)}, daemon=True)
    th.start()
    be = socketcan_backend(cfg)
    try:
        be.open()
        t0 = time.monotonic()
        last = 0
        while time.monotonic() - t0 < 0.3:
            m = be.read(time.monotonic() - t0)
            assert m.seq >= last
            last = m.seq
            be.write(0.5, -0.5, 0.0)
            time.sleep(0.001)
    finally:
        be.close()
        stop.append(1)
        th.join(5)
        emu.close()
    assert last > 100 and be.stats()["faults"] == 0
    assert emu.summary()["command_pairs"] > 50


def _cli_cfg(can_section, trigger, duration=2.5):
    return config.build({"hal": {"backend": "socketcan"}, "can": can_section,
                         "loop": {"trigger": trigger, "duration": duration, "priority": 0, "lock_memory": False,
                                  "overrun_policy": "count"},
                         "record": {"enabled": False}})


def _check_run(rc, path, lost_ok=0):
    import json
    s = json.loads(path.read_text())
    assert rc == 0 and s["faults"] == []
    assert s["timing"]["cycles"] + s["timing"]["overruns"] >= 2495   # the timer skips overrun cycles
    assert s["tracking"]["max_abs_sigma_after_tf"] < 2e-3
    be = s["backend"]
    assert be["counter_jumps"] <= lost_ok and be["bad_length"] == 0 and be["tx_failures"] == 0
    return s


def test_epneu_run_lockstep_over_the_virtual_bus(tmp_path):
    """The whole daemon (cli.run: arm, loop, supervisor, summary) on this backend, one cycle per
    sensor frame, against the emulator in lockstep (same process, python-can's virtual bus)."""
    from epneu_rt import cli

    base = make_cfg()["can"]
    cfg = _cli_cfg({k: base[k] for k in ("interface", "channel")} | {"stale_after_s": 0.5}, "sensor_frame")
    emu = BenchEmulator(cfg, lockstep=True)
    emu.open()
    stop = []
    th = threading.Thread(target=emu.run, kwargs={"stop": lambda: bool(stop)}, daemon=True)
    th.start()
    try:
        rc = cli.run(cfg, str(tmp_path / "summary.json"))
    finally:
        stop.append(1)
        th.join(5)
        emu.close()
    _check_run(rc, tmp_path / "summary.json")


@pytest.mark.slow
def test_epneu_run_timer_against_free_running_emulator_process(tmp_path):
    """The bench's configuration (timer trigger) against the emulator free-running at 1 kHz in
    another process, over python-can's udp_multicast bus (a private port: no cross-talk)."""
    import random
    import subprocess
    import sys

    from epneu_rt import cli

    port = random.randint(20000, 60000)
    group = "239.74.163.%d" % random.randint(10, 250)
    try:
        probe = can.Bus(interface="udp_multicast", channel=group, port=port)
        probe.shutdown()
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"udp_multicast unavailable here: {exc}")
    cfg = _cli_cfg({"interface": "udp_multicast", "channel": group, "stale_after_s": 0.2}, "timer")
    cfg = config.replace(cfg, {"can": {"bus_options": {"port": port}, "open_timeout_s": 20.0}})
    emu = subprocess.Popen([sys.executable, "-m", "epneu_rt.emulate", "--set", "can.interface=udp_multicast",
                            "--set", f"can.channel={group}", "--bus-option", f"port={port}", "--idle-exit", "2",
                            "--stats", str(tmp_path / "emu.json")],
                           cwd=os.path.join(os.path.dirname(__file__), ".."), stderr=subprocess.PIPE, text=True)
    try:
        rc = cli.run(cfg, str(tmp_path / "summary.json"))
    finally:
        emu.terminate()
        err = emu.communicate(timeout=20)[1]
    import json
    s = json.loads((tmp_path / "summary.json").read_text())
    kinds = {f["kind"] for f in s["faults"]}
    assert not kinds & HAL_FAULT_KINDS, (s["faults"], err)
    be = s["backend"]
    assert be["own_frames"] > 0 and be["command_conflicts"] == 0 and be["bad_length"] == 0
    assert be["counter_jumps"] <= 10 and be["tx_failures"] == 0   # UDP may drop a datagram under load
    assert s["timing"]["cycles"] + s["timing"]["overruns"] >= 2495
    if kinds:
        # Two processes on a loaded host: the emulated plant pauses when its process is not scheduled
        # (a real plant does not), which acts as a transport delay; the controller tolerates 5 ms
        # but not 10 ms (emulator --delay, lockstep). The CAN path is what this test is about: then
        # the faults must be the timing ones, and handled (latched, exit 3), never a HAL fault.
        assert kinds <= {"sensor_stale", "overrun", "stroke_limit", "position_jump", "speed_limit",
                         "tracking_divergence"}, kinds
        assert rc == 3
        return
    assert rc == 0 and s["tracking"]["max_abs_sigma_after_tf"] < 2e-3


HAL_FAULT_KINDS = {"stale", "bad_frames", "tx_queue_full", "tx_error", "bus_off", "can_error", "rx_error",
                   "no_sensor", "bad_command", "can_open"}


def test_emulator_transport_delay_in_lockstep():
    """--delay N: the valves act on the command of N periods earlier."""
    cfg = make_cfg(open_timeout_s=2.0)
    plant = StandInPlant()
    applied = []
    plant_write = plant.write
    plant.write = lambda u_P, u_N, now: (applied.append(u_P), plant_write(u_P, u_N, now))
    emu = BenchEmulator(cfg, lockstep=True, delay=3, plant=plant)
    commanded = []
    advance = emu.advance
    emu.advance = lambda u_P, u_N: (commanded.append(u_P), advance(u_P, u_N))
    emu.open()
    th = threading.Thread(target=emu.run, kwargs={"duration": 0.1, "idle_exit": 1.0}, daemon=True)
    th.start()
    be = socketcan_backend(cfg)
    be.open()
    n = 0
    try:
        while be.wait_for_sample(0.5):
            be.read(0.0)
            n += 1
            be.write(0.5 * (n % 9), -0.5 * (n % 9), 0.0)
    finally:
        be.close()
        th.join(5)
        emu.close()
    assert len(commanded) == len(applied) >= 100
    assert applied[:3] == [0.0, 0.0, 0.0] and applied[3:] == commanded[:-3]
    assert len(set(commanded)) > 5


def test_sync_before_the_first_cycle_waits_for_a_fresh_sample(rig):
    """Arming, its prediction and the recorder's start take seconds during which the backend
    does not read: what queued up is old. The loop's sync() drains it and waits for a fresh
    frame, so the first cycle does not fault on a stale bench that is in fact alive."""
    import threading

    be, peer = rig(stale_after_s=0.05)
    for _ in range(5):
        peer.sensor()
    time.sleep(0.2)                          # those are now older than stale_after_s
    sender = threading.Timer(0.1, peer.sensor)
    sender.start()
    try:
        assert be.sync(2.0) is True
        m = be.read(0.0)                     # fresh: no stale fault
        assert m.seq >= 6
    finally:
        sender.cancel()


def test_sync_without_a_sender_reports_false_and_the_read_is_stale(rig):
    be, peer = rig(stale_after_s=0.05)
    time.sleep(0.1)
    assert be.sync(0.1) is False
    with pytest.raises(HalOperationError) as e:
        be.read(0.0)
    assert e.value.kind == "stale"

"""Every CAN fault class through the whole daemon (cli.run: arm, loop, supervisor, recorder)
on python-can's virtual bus, against the bench emulator in lockstep: the fault is in the
summary and in the MCAP log, the cycle that detects it already commands 0 V, and every command
frame on the wire after it is the safe value with the safe flag set."""
import errno
import itertools
import json
import os
import threading
import time

import can
import numpy as np
import pytest

from epneu_rt import cli, config
from epneu_rt.sim.emulator import BenchEmulator
from epneu_rt.record.fields import FLAG_FAULTED
from epneu_rt.record import read_cycles
from hal import can_codec
from hal.socketcan import CAN_ERR_BUSOFF, CAN_ERR_CRTL, SocketCanBackend

LAYOUT = can_codec.load(os.path.join(os.path.dirname(__file__), "..", "hal", "epneu.dbc"))
CMD_P, SENS = LAYOUT[can_codec.CMD_P], LAYOUT[can_codec.SENSORS]
_ch = itertools.count()
INJECT_AFTER = 300   # command pairs the emulator has answered before the fault is injected


def _cfg(tmp_path, trigger="sensor_frame", max_tx_failures=3):
    return config.build({
        "hal": {"backend": "socketcan"},
        "can": {"interface": "virtual", "channel": f"daemon-{os.getpid()}-{next(_ch)}", "stale_after_s": 0.5,
                "max_bad_frames_per_s": 5.0, "max_tx_failures": max_tx_failures, "open_timeout_s": 5.0},
        "loop": {"trigger": trigger, "duration": 1.5, "priority": 0, "lock_memory": False,
                 "overrun_policy": "count", "trigger_timeout_s": 0.3},
        "record": {"enabled": True, "path": str(tmp_path / "run.mcap")},
    })


def _inject_bad_length(peer, cfg, emu):
    for _ in range(8):
        peer.send(can.Message(arbitration_id=cfg["can"]["ids"]["sensors"], data=b"\x01\x02", is_extended_id=False))


def _inject_counter_jumps(peer, cfg, emu):
    for k in range(8):
        data = SENS.encode(0.0, 5.0e5, 5.0e5, (emu.stats["sensor_frames"] + 37 * (k + 1)) & 0xFF)
        peer.send(can.Message(arbitration_id=cfg["can"]["ids"]["sensors"], data=data, is_extended_id=False))


def _inject_bus_off(peer, cfg, emu):
    peer.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))


def _inject_error_frame(peer, cfg, emu):
    peer.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])))


def _inject_stop_sensors(peer, cfg, emu):
    emu.silenced = True


CASES = {  # name -> (injector, expected fault kinds)
    "bad_length": (_inject_bad_length, {"bad_frames"}),
    "counter_jumps": (_inject_counter_jumps, {"bad_frames"}),
    "bus_off": (_inject_bus_off, {"bus_off"}),
    "error_frame": (_inject_error_frame, {"can_error"}),
    "stale": (_inject_stop_sensors, {"sensor_stale", "stale"}),
    "tx_queue_full": (None, {"tx_queue_full"}),
}


def _run_daemon(cfg, emu, tmp_path, inject):
    """cli.run against the emulator (lockstep, own thread); ``inject()`` runs once the emulator
    has answered INJECT_AFTER command pairs. Returns (exit code, summary, frames seen on the bus)."""
    wire = can.Bus(interface="virtual", channel=cfg["can"]["channel"])   # candump's view
    stop = []

    def injector():
        while not stop and emu.stats["command_pairs"] < INJECT_AFTER:
            time.sleep(0.002)
        if not stop and inject is not None:
            inject()

    th = threading.Thread(target=emu.run, kwargs={"stop": lambda: bool(stop)}, daemon=True)
    ti = threading.Thread(target=injector, daemon=True)
    th.start()
    ti.start()
    try:
        rc = cli.run(cfg, str(tmp_path / "s.json"))
    finally:
        stop.append(1)
        th.join(5)
        ti.join(5)
        emu.close()
    frames = []
    while (m := wire.recv(0.0)) is not None:
        frames.append(m)
    wire.shutdown()
    return rc, json.loads((tmp_path / "s.json").read_text()), frames


# stale and tx_queue_full in the default run; bus_off, error_frame, bad_length and
# counter_jumps with the slow ones (a daemon over CAN each)
SLOW_CASES = {"bus_off", "error_frame", "bad_length", "counter_jumps"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_CASES else n
                                  for n in sorted(CASES)])
def test_can_fault_reaction_through_the_daemon(tmp_path, name, monkeypatch):
    inject, expected = CASES[name]
    # in lockstep a lost command also stops the sensor frames (the emulator waits for it), so a
    # streak of failed sends would show as sensor_stale first; one failure faults here (the
    # streak counting itself is tested in test_socketcan.py)
    cfg = _cfg(tmp_path, max_tx_failures=1 if name == "tx_queue_full" else 3)
    emu = BenchEmulator(cfg, lockstep=True)
    emu.open()
    emu.silenced = False
    orig_send_sample = emu.send_sample

    def send_sample():
        if not emu.silenced:
            orig_send_sample()
    emu.send_sample = send_sample

    attempted = []
    if name == "tx_queue_full":
        # the kernel's ENOBUFS, as python-can raises it, on every send after the injection point
        real_init = SocketCanBackend.open

        def open_(self):
            real_init(self)
            bus_send = self.bus.send

            def send(msg, timeout=None):
                if emu.stats["command_pairs"] >= INJECT_AFTER:
                    attempted.append(msg)
                    raise can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS)
                return bus_send(msg, timeout)
            self.bus.send = send
        monkeypatch.setattr(SocketCanBackend, "open", open_)

    peer = can.Bus(interface="virtual", channel=cfg["can"]["channel"])
    try:
        rc, s, frames = _run_daemon(cfg, emu, tmp_path, inject and (lambda: inject(peer, cfg, emu)))
    finally:
        peer.shutdown()
    kinds = [f["kind"] for f in s["faults"]]
    assert rc == 3 and kinds and kinds[0] in expected, (kinds, s["backend"])
    log = read_cycles(str(tmp_path / "run.mcap"))
    assert not log.truncated
    assert log.faults and log.faults[0]["kind"] == kinds[0]
    flags = log.column("flags").astype(int)
    faulted = (flags & FLAG_FAULTED) != 0
    k = int(np.argmax(faulted))
    assert faulted[k] and faulted[k:].all() and k >= INJECT_AFTER - 5
    # the detecting cycle already commands the safe value
    assert log.column("u_P")[k] == 0.0 and log.column("u_N")[k] == 0.0
    if name == "tx_queue_full":
        # nothing reaches the wire any more (the servo-distributors' own command timeout is the
        # last line: configs/bench.yaml); the daemon keeps trying, with the safe value only
        assert s["backend"]["tx_failures"] >= cfg["can"]["max_tx_failures"]
        cmd = [CMD_P.decode(m.data) for m in attempted if m.arbitration_id == cfg["can"]["ids"]["command_p"]]
        assert len(cmd) >= 2 and all(c[0] == 0.0 and c[3] == 1 for c in cmd[1:])
        return
    # on the wire: the last commands before the fault were live, every one after it is 0 V, safe
    cmds = [CMD_P.decode(f.data) for f in frames if f.arbitration_id == cfg["can"]["ids"]["command_p"]]
    volts = [c[0] for c in cmds]
    safe = [c[3] for c in cmds]
    first_safe = next(i for i in range(len(cmds)) if i > 10 and safe[i] == 1)
    assert any(abs(v) > 0 for v in volts[:first_safe])
    assert all(v == 0.0 for v in volts[first_safe:]) and all(safe[first_safe:])


@pytest.mark.slow
def test_foreign_ids_are_ignored_by_the_daemon(tmp_path):
    cfg = _cfg(tmp_path)
    emu = BenchEmulator(cfg, lockstep=True)
    emu.open()
    peer = can.Bus(interface="virtual", channel=cfg["can"]["channel"])

    def inject():
        for i in range(20):
            peer.send(can.Message(arbitration_id=0x123 + i, data=b"\xde\xad\xbe\xef", is_extended_id=False))

    try:
        rc, s, _ = _run_daemon(cfg, emu, tmp_path, inject)
    finally:
        peer.shutdown()
    assert rc == 0 and s["faults"] == []
    assert s["backend"]["foreign_ids"] == 20

"""scripts/hil/check.py tells capture loss from the daemon's own loss (issue 13); check_fault.py
checks the injected-fault run (issue 27: the load to 0 N in the safe cycle); controller_of.py gives
the HIL daemon configs/sim.yaml's controller.

A synthetic HIL result folder (what scripts/hil/inner leaves): a real MCAP log written by the
Recorder, a candump log of frames encoded by cantools from the project's DBC, the daemon's
summary and the emulator's stats. Frames missing from the capture pass as capture loss when
candump's drop counter (``DROPCOUNT``, ``-d``) accounts for them, and fail the checks when it
does not; a daemon that really sent fewer frames than its cycles fails whatever candump says.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import cantools
import pytest

from conftest import ROOT
from epneu_rt.record import Recorder
from epneu_rt.record.fields import FIELD_INDEX, FIELD_NAMES, FLAG_FAULTED, FLAG_SAFE_STOP

CYCLES = 400
CHECK = os.path.join(ROOT, "scripts", "hil", "check.py")


def _u(k):
    return round(0.5 + 0.001 * (k % 300), 3)


def _f(k):
    return round(500.0 * math.sin(0.5 * k * 0.001), 1)


def _row(k, u_P, flags, f_ext_ref, f_ext):
    """One synthetic cycle row of cycle k (1 ms apart): u_N = -u_P, every other field 0."""
    r = [0.0] * len(FIELD_NAMES)
    r[FIELD_INDEX["t"]] = k * 0.001
    r[FIELD_INDEX["seq"]] = k
    r[FIELD_INDEX["u_P"]], r[FIELD_INDEX["u_N"]] = u_P, -u_P
    r[FIELD_INDEX["flags"]] = flags
    r[FIELD_INDEX["f_ext_ref"]], r[FIELD_INDEX["f_ext"]] = f_ext_ref, f_ext
    return tuple(r)


def _make_out(out, drop_frames=0, drop_reported=0, daemon_short=0, load=False, safe_load_force=0.0,
              load_late=False):
    """A HIL result folder for a clean run of CYCLES cycles; ``drop_frames`` command frames
    removed from the capture, ``drop_reported`` the DROPCOUNT total candump printed,
    ``daemon_short`` cycles whose commands the daemon never sent (its counter says so).
    ``load``: the daemon commanded the perturbation actuator (issue 27): a load command before
    each command pair, a load measurement before each sensor frame (the emulator's order: the
    sensor frame triggers the cycle), f_ext_ref/f_ext in the log;
    ``safe_load_force``: the force the final safe load frame carries (0 N when correct);
    ``load_late``: the emulator's order before the fix, the HIL's with the cascade: each load
    frame after the commands answering its sample, so each cycle logs the previous sample's
    force (the first none) and the daemon reads one load frame fewer than its cycles."""
    db = cantools.database.load_file(os.path.join(ROOT, "hal", "epneu.dbc"))
    out.mkdir()
    # the log: CYCLES control cycles and the final safe write
    rec = Recorder(str(out / "hil.mcap"), metadata={"design": {"tf": 1.0}})
    rec.start()
    for k in range(CYCLES + 1):
        stop = k == CYCLES
        if load_late:               # the previous sample's force, read a cycle late
            f_ext = _f(k - 1) - 2.0 if k > 0 else math.nan
        else:
            f_ext = _f(k) - 2.0 if load else math.nan
        rec.record(_row(k, 0.0 if stop else _u(k), FLAG_SAFE_STOP if stop else 0,
                        (0.0 if stop else _f(k)) if load else math.nan, f_ext))
    rec.close()
    # the wire: a sensor frame and a command pair per cycle, a status frame every 10
    lines, sent = [], 0
    ts = 1000.0

    def frame(fid, data):
        nonlocal ts
        ts += 0.0002
        lines.append(f"({ts:.6f}) vcan0 {fid:03X}#{data.hex().upper()}\n")

    def status(state, c):
        frame(0x301, db.encode_message(0x301, {"state": state, "counter": c, "fault": 0, "tx_failures": 0,
                                               "bad_frames": 0, "error_frames": 0, "cycles": c}))

    status(0, 0)
    sent += 1
    for k in range(CYCLES + 1):
        if load and not load_late:
            frame(0x202, db.encode_message(0x202, {"force": _f(k) - 2.0, "counter": k & 0xFF}))
        frame(0x201, db.encode_message(0x201, {"position": 0.0, "p_P": 3e5, "p_N": 3e5, "counter": k & 0xFF}))
        if k >= CYCLES - daemon_short and k < CYCLES:
            continue                    # the daemon did not send these
        safe = k == CYCLES
        u = 0.0 if safe else _u(k)
        if load:
            frame(0x103, db.encode_message(0x103, {"force": safe_load_force if safe else _f(k), "counter": (k + 1) & 0xFF,
                                                   "sample_counter": k & 0xFF, "safe": int(safe)}))
            sent += 1
        for fid, v in ((0x101, u), (0x102, -u)):
            frame(fid, db.encode_message(fid, {"voltage": v, "counter": (k + 1) & 0xFF,
                                               "sample_counter": k & 0xFF, "safe": int(safe)}))
            sent += 1
        if load_late:
            frame(0x202, db.encode_message(0x202, {"force": _f(k) - 2.0, "counter": k & 0xFF}))
        if k % 10 == 0:
            status(2 if safe else 1, k // 10 + 1)
            sent += 1
        if k == 200:
            lines.append("(1000.1) vcan0 201#0102\n(1000.1) vcan0 123#DEADBEEF\n"
                         "(1000.1) vcan0 00000201#0011223344556677\n(1000.1) vcan0 201#R\n")
    # capture loss: drop command pairs from the middle
    if drop_frames:
        idx = [i for i, ln in enumerate(lines) if " 101#" in ln or " 102#" in ln][100:100 + drop_frames]
        lines = [ln for i, ln in enumerate(lines) if i not in set(idx)]
    if drop_reported:
        lines.insert(len(lines) // 2, f"DROPCOUNT: dropped {drop_reported} CAN frames on 'vcan0' socket "
                                      f"(total drops {drop_reported})\n")
    (out / "candump.log").write_text("".join(lines))
    n_status = 1 + sum(1 for k in range(CYCLES + 1) if k % 10 == 0)
    load_section = {"load": {"rms_error": 2.0, "max_abs_error": 2.0, "max_abs_ref": 100.0, "cycles": CYCLES}} if load else {}
    (out / "summary.json").write_text(json.dumps({**load_section,
        "timing": {"cycles": CYCLES, "trigger": "sensor_frame", "wall_s": 1.0, "realtime_factor": 1.0},
        "tracking": {"sigma_at_tf": 1e-6, "max_abs_sigma_after_tf": 1e-4},
        "faults": [],
        "record": {"messages": CYCLES + 1, "stop_rows": 1, "dropped": 0, "lost": 0},
        "backend": {"bad_length": 1, "foreign_ids": 1, "error_frames": 0, "tx_failures": 0, "counter_jumps": 0,
                    "rx_errors": 0, "tx_frames": sent, "status_frames": n_status,
                    "load_frames": (CYCLES - 1 if load_late else CYCLES + 1) if load else 0}}))
    n_load = CYCLES + 1 - daemon_short if load else 0
    (out / "emulator.json").write_text(json.dumps({"bad_commands": 0, "command_frames": sent - n_status - n_load}))
    (out / "inner.rc").write_text("0\n")
    return out


def _check(out):
    r = subprocess.run([sys.executable, CHECK, str(out), "--duration", str(CYCLES / 1000)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    failed = [ln for ln in r.stdout.splitlines() if "[FAIL]" in ln]
    return r.returncode, failed, r.stdout


def test_a_clean_capture_passes(tmp_path):
    rc, failed, text = _check(_make_out(tmp_path / "o"))
    assert rc == 0 and not failed, text


@pytest.mark.parametrize("dropped", [1, 2, 30])
def test_capture_drops_that_candump_reports_are_capture_loss(tmp_path, dropped):
    rc, failed, text = _check(_make_out(tmp_path / "o", drop_frames=dropped, drop_reported=dropped))
    assert rc == 0 and not failed, text
    assert "capture loss, not the daemon's" in text


@pytest.mark.parametrize("dropped", [2, 30])
def test_frames_missing_beyond_what_candump_reports_fail(tmp_path, dropped):
    rc, failed, text = _check(_make_out(tmp_path / "o", drop_frames=dropped, drop_reported=0))
    assert rc == 1
    assert any("the daemon's frames are on the wire" in ln for ln in failed), text


def test_a_daemon_that_did_not_send_fails_whatever_candump_says(tmp_path):
    rc, failed, text = _check(_make_out(tmp_path / "o", daemon_short=5, drop_reported=50))
    assert rc == 1
    # its own counter agrees with the capture, but the emulator (and the log) miss the commands
    assert any("emulator received every control cycle's command pair" in ln for ln in failed), text


def test_the_load_both_ways_passes(tmp_path):
    """The daemon commanded the load (issue 27): its frames before the valves', the node's
    measurements, 0 N with the safe flag at the stop, the log's f_ext_ref on the wire, Fig. 2."""
    rc, failed, text = _check(_make_out(tmp_path / "o", load=True))
    assert rc == 0 and not failed, text
    for name in ("load command before the valves' in every cycle", "load measurement frames from the load node",
                 "the safe state sends the load 0 N", "wire load forces = recorded f_ext_ref",
                 "each cycle's measured load is its own sample's",
                 "Fig. 2 from the log", "epneu-report draws Fig. 2"):
        assert f"[ok] {name}" in text, text
    assert (tmp_path / "o" / "report" / "perturbation.png").stat().st_size > 0


def test_load_frames_a_cycle_late_fail(tmp_path):
    """The HIL with the force cascade before the emulator's fix: each load frame on the wire after
    the commands answering its sample, the log's force one sample late, the daemon one load frame
    short. The per-cycle check names it (and the count check, as in that run)."""
    rc, failed, text = _check(_make_out(tmp_path / "o", load=True, load_late=True))
    assert rc == 1
    assert any("each cycle's measured load is its own sample's" in ln for ln in failed), text
    assert any("load measurement frames from the load node" in ln for ln in failed), text
    assert "0 of 400 cycles read the load frame of the sample they answer" in text, text


def test_a_safe_state_that_leaves_the_load_pushing_fails(tmp_path):
    rc, failed, text = _check(_make_out(tmp_path / "o", load=True, safe_load_force=250.0))
    assert rc == 1
    assert any("the safe state sends the load 0 N" in ln for ln in failed), text


# --- the injected-fault run (issue 27 item 5): scripts/hil/check_fault.py ----------------------------
CHECK_FAULT = os.path.join(ROOT, "scripts", "hil", "check_fault.py")
FAULT_CYCLE = 150                   # the sample that carries the position beyond the stroke


def _make_fault_out(out, safe_load="same", valves_late=0, push_after=False, name_fault=True, drop_reported=0):
    """A HIL result folder with OUT/fault as scripts/hil/fault leaves it: the daemon commands
    the load, sample FAULT_CYCLE carries a position beyond the stroke, the daemon answers it with
    the safe state and exits (code 3). ``safe_load``: "same" (the 0 N load frame first, in the
    safe cycle: correct), "late" (one cycle after the valves' safe frames), "missing" (the load
    keeps its reference); ``valves_late``: cycles of ordinary commands after the cause before the
    safe cycle; ``push_after``: a non-zero load frame after the safe one; ``name_fault``: the
    summary, log line and MCAP name the fault; ``drop_reported``: a DROPCOUNT in the capture."""
    db = cantools.database.load_file(os.path.join(ROOT, "hal", "epneu.dbc"))
    fdir = out / "fault"
    fdir.mkdir(parents=True)
    k_safe = FAULT_CYCLE + valves_late                  # the cycle that sends the safe state
    last = k_safe + 3                                   # the daemon held the safe value, then stopped
    lines, ts, counter = [], 2000.0, 0

    def frame(fid, fields):
        nonlocal ts
        ts += 0.0002
        lines.append(f"({ts:.6f}) vcan0 {fid:03X}#{db.encode_message(fid, fields).hex().upper()}\n")

    def commands(k, u, force, safe, load_safe=None):
        nonlocal counter
        counter = (counter + 1) & 0xFF
        ls = safe if load_safe is None else load_safe
        frame(0x103, {"force": force, "counter": counter, "sample_counter": k & 0xFF, "safe": int(ls)})
        for fid, v in ((0x101, u), (0x102, -u)):
            frame(fid, {"voltage": v, "counter": counter, "sample_counter": k & 0xFF, "safe": int(safe)})

    for k in range(last + 1):
        y = 0.137 if k >= FAULT_CYCLE else 0.0369
        frame(0x201, {"position": y, "p_P": 3e5, "p_N": 3e5, "counter": k & 0xFF})
        frame(0x202, {"force": _f(k + 3000) - 2.0, "counter": k & 0xFF})
        if k < k_safe:
            commands(k, _u(k), _f(k + 3000), False)
        elif k == k_safe:
            if safe_load == "same":
                commands(k, 0.0, 0.0, True)
            else:                       # the valves close, the load keeps its reference this cycle
                commands(k, 0.0, _f(k + 3000), True, load_safe=False)
            frame(0x301, {"state": 2, "counter": 1, "fault": 0, "tx_failures": 0, "bad_frames": 0,
                          "error_frames": 0, "cycles": k})
        else:
            late = safe_load == "missing" or (safe_load == "late" and k == k_safe) or (push_after and k == last)
            force = _f(k + 3000) if late else 0.0
            commands(k, 0.0, force, True, load_safe=not late)
    if drop_reported:
        lines.insert(len(lines) // 2, f"DROPCOUNT: dropped {drop_reported} CAN frames on 'vcan0' socket "
                                      f"(total drops {drop_reported})\n")
    (fdir / "candump.log").write_text("".join(lines))
    kind = "position_jump" if name_fault else "internal_error"
    fault = {"t": FAULT_CYCLE * 0.001, "kind": kind, "detail": {"position": 0.137, "previous": 0.0369}}
    rec = Recorder(str(fdir / "fault.mcap"), metadata={"design": {"tf": 1.0}})
    rec.start()
    for k in range(k_safe + 2):
        stop, faulted = k == k_safe + 1, k == k_safe
        live = not (stop or faulted)
        if faulted:
            rec.record_fault(fault["t"], kind, fault["detail"])
        rec.record(_row(k, _u(k) if live else 0.0,
                        FLAG_SAFE_STOP | FLAG_FAULTED if stop else FLAG_FAULTED if faulted else 0,
                        _f(k + 3000) if live else 0.0, _f(k + 3000) - 2.0))
    rec.close()
    (fdir / "summary.json").write_text(json.dumps({"faults": [fault], "timing": {"cycles": k_safe + 1}}))
    (fdir / "daemon.err").write_text(f"ERROR epneu_rt.runtime.loop: fault at t={fault['t']:.4f} s: {kind} "
                                     f"{fault['detail']}\n")
    (fdir / "emulator.json").write_text(json.dumps({"last_load_ref": 0.0 if safe_load != "missing" else 300.0,
                                                    "load_safe_commands": 0 if safe_load == "missing" else 4,
                                                    "load_max_abs_ref": 500.0}))
    (fdir / "fault.rc").write_text("3\n")
    return out


def _check_fault(out):
    r = subprocess.run([sys.executable, CHECK_FAULT, str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    failed = [ln for ln in r.stdout.splitlines() if "[FAIL]" in ln]
    return r.returncode, failed, r.stdout


def test_fault_run_with_the_load_to_0_N_in_the_safe_cycle_passes(tmp_path):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o"))
    assert rc == 0 and not failed, text
    for name in ("the injected cause on the wire", "the load was commanded when the fault came",
                 "0 N load and safe valves in the same cycle, the load frame first",
                 "the safe cycle answers the bad sample or the next", "no non-zero load command after it",
                 "the summary names the fault", "the MCAP log names the fault", "MCAP readable to its end"):
        assert f"[ok] {name}" in text, text
    assert json.loads((tmp_path / "o" / "fault" / "fault-result.json").read_text())["passed"] is True


def test_fault_run_with_the_load_0_N_one_cycle_after_the_valves_fails(tmp_path):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o", safe_load="late"))
    assert rc == 1
    assert any("0 N load and safe valves in the same cycle" in ln for ln in failed), text


def test_fault_run_without_a_0_N_load_frame_fails(tmp_path):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o", safe_load="missing"))
    assert rc == 1
    assert any("a safe load frame at 0 N" in ln for ln in failed), text
    assert any("the emulator's load node ended at 0 N" in ln for ln in failed), text


def test_fault_run_with_the_load_pushing_again_after_the_safe_frame_fails(tmp_path):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o", push_after=True))
    assert rc == 1
    assert any("no non-zero load command after it" in ln for ln in failed), text


@pytest.mark.parametrize("late, fails", [(1, False), (2, True)])
def test_fault_run_safe_state_at_most_one_cycle_after_the_cause(tmp_path, late, fails):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o", valves_late=late))
    assert (rc == 1) == fails, text
    assert any("<= 1 cycle after the cause" in ln for ln in failed) == fails, text


def test_fault_run_whose_log_does_not_name_the_fault_fails(tmp_path):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o", name_fault=False))
    assert rc == 1
    assert any("the summary names the fault" in ln for ln in failed), text


def test_fault_run_with_capture_drops_cannot_prove_the_order(tmp_path):
    rc, failed, text = _check_fault(_make_fault_out(tmp_path / "o", drop_reported=1))
    assert rc == 1
    assert any("order not provable" in ln for ln in failed), text


# --- the HIL's controller: configs/sim.yaml's (+ HIL_CONFIG), scripts/hil/controller_of.py -------------
CONTROLLER_OF = os.path.join(ROOT, "scripts", "hil", "controller_of.py")


def _hil_controller(tmp_path, *overlays, world=False):
    out = tmp_path / "hil-controller.yaml"
    extra = ["--plant", str(tmp_path / "hil-world.yaml")] if world else []
    r = subprocess.run([sys.executable, CONTROLLER_OF, str(out), *extra, *overlays], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    return r, out


def test_the_hil_daemon_runs_the_main_jobs_controller(tmp_path):
    """The daemon's stack in the HIL (bench.yaml, the twin overlay, the files written) has the
    controller, reference and disturbance of configs/sim.yaml, which today is the loaded force
    cascade's (setting G before issue 27 item 3); the emulator's world (bench.yaml, the overlay,
    the plant file) has sim.yaml's plant, its load model pid_cylinder included, and its sensors;
    the link, the safety and the loop stay the HIL's."""
    from epneu_rt import config as config_mod
    from epneu_rt.config.fields import as_dict

    r, out = _hil_controller(tmp_path, world=True)
    assert r.returncode == 0, r.stderr
    world = str(tmp_path / "hil-world.yaml")
    base = [os.path.join(ROOT, "configs", f) for f in ("bench.yaml", "twin-overlay.yaml")]
    sim = as_dict(config_mod.load([os.path.join(ROOT, "configs", "sim.yaml")], []))
    hil = as_dict(config_mod.load(base + [world, str(out)], ["load.enabled=true"]))
    for key in ("controller", "reference", "disturbance"):
        assert hil[key] == sim[key], key
    assert hil["controller"]["kind"] == "force_cascade"
    emu = as_dict(config_mod.load(base + [world], ["load.enabled=true"]))
    assert emu["plant"] == sim["plant"] and emu["sensors"] == sim["sensors"]
    assert emu["plant"]["load_actuator"]["kind"] == "pid_cylinder"
    bench = as_dict(config_mod.load(base, []))
    for key in ("can", "safety", "loop"):
        assert hil[key] == bench[key], key


def test_hil_config_plays_the_loaded_cascade(tmp_path):
    """HIL_CONFIG = the loaded cascade's overlays merged over configs/sim.yaml (today the same main job):
    the daemon runs its controller (kind, cascade section, compensation, the model's mass), its
    reference and disturbance; the emulator plays its plant, the load model pid_cylinder
    included; the link and the safety stay the HIL's."""
    from epneu_rt import config as config_mod
    from epneu_rt.config.fields import as_dict
    from epneu_rt.sim.world import load_modelled

    overlays = ["configs/twin-load.yaml", "configs/twin-cascade.yaml", "configs/twin-load-cascade.yaml"]
    r, out = _hil_controller(tmp_path, *overlays, world=True)
    assert r.returncode == 0, r.stderr
    assert "force_cascade" in r.stdout and "pid_cylinder" in r.stdout
    world = str(tmp_path / "hil-world.yaml")
    want = as_dict(config_mod.load([os.path.join(ROOT, "configs", "sim.yaml")]
                                   + [os.path.join(ROOT, f) for f in overlays], []))
    base = [os.path.join(ROOT, "configs", f) for f in ("bench.yaml", "twin-overlay.yaml")]
    daemon = as_dict(config_mod.load(base + [world, str(out)], ["load.enabled=true"]))
    for key in ("controller", "reference", "disturbance"):
        assert daemon[key] == want[key], key
    c = daemon["controller"]
    assert c["kind"] == "force_cascade" and c["model"]["mass"] == 4.0
    assert c["cascade"]["flip_target"] == "last_slide" and c["compensation"]["coulomb_friction"] == 109.91
    emu_cfg = config_mod.load(base + [world], ["load.enabled=true", "can.channel=vcan0"])
    assert as_dict(emu_cfg)["plant"] == want["plant"] and as_dict(emu_cfg)["sensors"] == want["sensors"]
    assert as_dict(emu_cfg)["sim"]["delay_cycles"] == want["sim"]["delay_cycles"]
    assert emu_cfg["plant"]["load_actuator"]["kind"] == "pid_cylinder" and load_modelled(emu_cfg)
    bench = as_dict(config_mod.load(base, []))
    for key in ("can", "safety", "loop"):
        assert daemon[key] == bench[key], key


def test_hil_config_selects_the_cascade_over_sim_yaml(tmp_path):
    from epneu_rt import config as config_mod
    from epneu_rt.config.fields import as_dict

    r, out = _hil_controller(tmp_path, "configs/twin-cascade.yaml")
    assert r.returncode == 0, r.stderr
    assert "force_cascade" in r.stdout
    base = [os.path.join(ROOT, "configs", f) for f in ("bench.yaml", "twin-overlay.yaml")]
    hil = as_dict(config_mod.load(base + [str(out)], []))
    want = as_dict(config_mod.load([os.path.join(ROOT, "configs", f) for f in ("sim.yaml", "twin-cascade.yaml")], []))
    assert hil["controller"] == want["controller"] and hil["controller"]["kind"] == "force_cascade"
    assert hil["can"] == as_dict(config_mod.load(base, []))["can"]     # the link stays the HIL's


def test_hil_config_with_a_bad_file_exits_2_naming_it(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("controller:\n  kind: no_such_controller\n")
    r, _out = _hil_controller(tmp_path, str(bad))
    assert r.returncode == 2
    assert "controller.kind" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr

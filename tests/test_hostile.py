"""Hostile but realistic use of the real CLI (issue 13): paths that cannot be written, two
daemons on one output or one bench. Each must be refused before anything moves: exit 2 and
one line naming the key (or the holder's PID). The path checks run epneu-run's main in this
process (conftest's ``epneu_run_here``); what needs a process of its own (two daemons, a
bounded time for hostile values and files) runs the console script."""
import os
import subprocess
import time

import pytest

from conftest import BIN, ROOT, epneu_run


def _one_line(r):
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.mark.parametrize("flag, key", [("--output", "record.path"), ("--summary", "--summary")])
def test_a_directory_as_output_or_summary(tmp_path, epneu_run_here, flag, key):
    args = ["--fast", "--duration", "0.1", "--quiet", flag, str(tmp_path)]
    if flag == "--summary":
        args += ["--no-record"]
    r = epneu_run_here(*args)
    assert r.returncode == 2
    line = _one_line(r)
    assert key in line and "directory" in line


@pytest.mark.parametrize("flag, key", [("--output", "record.path"), ("--summary", "--summary")])
def test_a_device_as_output_or_summary(epneu_run_here, flag, key):
    args = ["--fast", "--duration", "0.1", "--quiet", flag, "/dev/full"]
    if flag == "--summary":
        args += ["--no-record"]
    r = epneu_run_here(*args)
    assert r.returncode == 2 and key in _one_line(r) and "not a regular file" in r.stderr


def test_an_output_folder_that_cannot_be_created(tmp_path, epneu_run_here):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = epneu_run_here("--fast", "--duration", "0.1", "--quiet", "--output", str(blocker / "sub" / "run.mcap"))
    assert r.returncode == 2 and "record.path" in _one_line(r)


@pytest.mark.slow
def test_a_second_daemon_on_the_same_output_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "same.mcap"
    first = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "30",
                              "--output", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        for line in first.stderr:          # the lock is taken before arming
            if "armed:" in line:
                break
        r = epneu_run("--config", "configs/ideal.yaml", "--fast", "--duration", "0.1", "--quiet", "--output", str(out))
        assert r.returncode == 2
        line = _one_line(r)
        assert f"PID {first.pid}" in line and str(out) in line
    finally:
        first.terminate()
        first.communicate(timeout=60)
    assert first.returncode == 0
    # the lock goes with its holder: the same output can be used again
    r = epneu_run("--config", "configs/ideal.yaml", "--fast", "--duration", "0.1", "--quiet", "--output", str(out))
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("value", ["", "somewhere/"])
def test_an_output_that_names_no_file(epneu_run_here, value):
    r = epneu_run_here("--fast", "--duration", "0.1", "--output", value)
    assert r.returncode == 2 and "--output" in _one_line(r)


@pytest.mark.parametrize("args, name", [(["--rate", "-5"], "--rate"), (["--rate", "nan"], "--rate"),
                                        (["--rate", "inf"], "--rate"), (["--rate", "0"], "--rate"),
                                        (["--duration", "nan"], "--duration"), (["--resend", "-1"], "--resend"),
                                        (["--idle-exit", "inf"], "--idle-exit"), (["--stats", "dir/"], "--stats")])
def test_the_emulator_refuses_bad_arguments_at_once(args, name):
    # before: a negative or non-finite rate ran for ever at full CPU; 0 became 1000 Hz
    r = subprocess.run([os.path.join(BIN, "epneu-emulator"), "--set", "can.interface=virtual", *args],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 2
    assert _one_line(r).startswith(f"epneu-emulator: {name}:")


@pytest.mark.slow
def test_a_first_cycle_long_after_arming_is_a_fault(tmp_path):
    """Between the design (arming's x(0)) and the first cycle the bench is left to itself; a
    process held up there (here: stopped for 6 s, as a SCHED_FIFO hog on its CPU did for 10 s)
    must not start controlling on that stale design as if nothing happened."""
    import json
    import signal as sig

    summ = tmp_path / "s.json"
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "1",
                          "--no-record", "--summary", str(summ)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stderr:
        if "armed:" in line:
            p.send_signal(sig.SIGSTOP)
            time.sleep(6.0)
            p.send_signal(sig.SIGCONT)
            break
    _, err = p.communicate(timeout=120)
    assert p.returncode == 3, err
    s = json.loads(summ.read_text())
    assert s["faults"][0]["kind"] == "start_delay" and s["faults"][0]["t"] == 0.0
    assert s["timing"]["start_delay_s"] > 5.0


def _foreign_mcap(path, payload, with_recording_metadata):
    import json as _json

    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        if with_recording_metadata:
            w.add_metadata("recording", {"run_id": '"x"'})
        schema = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/epneu/cycle", "json", schema)
        w.add_message(ch, 0, _json.dumps(payload).encode(), 0)
        w.finish()


@pytest.mark.parametrize("payload, meta, words", [({"a": 1}, False, "not an epneu-rt log"),
                                                  ([1, 2, 3], True, "not an object")])
def test_report_refuses_foreign_or_malformed_logs(tmp_path, payload, meta, words):
    # before: exit 0 with "0 cycles" on another tool's MCAP; a traceback on JSON arrays
    path = tmp_path / "other.mcap"
    _foreign_mcap(path, payload, meta)
    r = subprocess.run([os.path.join(BIN, "epneu-report"), str(path), "--out", str(tmp_path / "rep")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and words in _one_line(r)


@pytest.mark.slow
def test_report_refuses_a_flipped_bit_and_is_quiet_under_head(tmp_path):
    out = tmp_path / "run.mcap"
    r = epneu_run("--fast", "--duration", "2", "--quiet", "--output", str(out))
    assert r.returncode == 0, r.stderr
    # `| head`: the reader leaves after one line; no BrokenPipeError, exit 0
    p = subprocess.run(f"set -o pipefail; {os.path.join(BIN, 'epneu-report')} {out} --out {tmp_path / 'rep'} | head -1",
                       shell=True, capture_output=True, text=True, timeout=120, executable="/bin/bash")
    assert p.returncode == 0 and "Error" not in p.stderr and p.stdout.count("\n") == 1, p.stderr
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0x10               # one bit in the middle of a finished file
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    r = subprocess.run([os.path.join(BIN, "epneu-report"), str(bad), "--out", str(tmp_path / "rep2")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "corrupt" in _one_line(r)


@pytest.mark.parametrize("setting, key", [
    ("controller.tf=1e308", "controller.tf"), ("controller.tf=1e6", "controller.tf"),
    ("plant.mass=1e-300", "plant.mass"), ("controller.model.mass=1e-300", "controller.model.mass"),
    ("loop.duration=1e308", "loop.duration"), ("record.queue_size=1e12", "record.queue_size"),
    ("sensors.position_resolution=1e308", "sensors.position_resolution"), ("plant.stroke=1e-9", "plant.stroke"),
    ("record.rotate_s=1e-9", "record.rotate_s"), ("controller.observer.k1=1e308", "controller.observer.k1"),
    ("controller.differentiator.L=1e308", "controller.differentiator.L"), ("loop.rate_hz=1", "loop.rate_hz"),
    ("sim.substeps=.nan", "sim.substeps")])
def test_physically_meaningless_values_are_refused_naming_the_key(setting, key, epneu_run_here):
    # before: tracebacks (OverflowError, LinAlgError, ZeroDivisionError), or accepted and
    # driven to the end stop with no fault (position_resolution 1e308); rate 1 Hz blamed tF.
    # In process: a configuration error needs no process of its own (13 cases)
    r = epneu_run_here("--fast", "--no-record", "--duration", "0.1", "--set", setting)
    assert r.returncode == 2
    assert _one_line(r).startswith(f"epneu-run: config error: {key}:"), r.stderr


def test_hostile_files_are_refused_in_bounded_time(tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(b"loop: {rate_hz: 1000}\n\xff\xfe\n")
    bomb = tmp_path / "bomb.yaml"           # 417 bytes that expand to 4.8 million values
    rows = ['a: &a ["x","x","x","x","x","x","x","x","x"]']
    for prev, name in zip("abcdef", "bcdefg"):
        rows.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * 9) + "]")
    bomb.write_text("\n".join(rows) + "\ncontroller: {q: *g}\n")
    big = tmp_path / "big.yaml"
    big.write_text("# " + "x" * (2 << 20) + "\n")
    for path, words in ((bad, "not UTF-8"), (bomb, "expands to more than"), (big, "larger than"),
                        ("/dev/zero", "larger than")):
        # the bound is the run's timeout (a hang or a minute-long expansion fails it), not a speed
        r = epneu_run("--config", str(path), "--fast", timeout=120)
        assert r.returncode == 2 and words in _one_line(r), (path, r.stderr)

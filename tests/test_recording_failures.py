"""Recording failures through the real CLI (issue 13): a lost log is never a success.

A full disk (a real 2 MB tmpfs, filled with a real file: ENOSPC from the kernel), the writer
process killed (SIGKILL) or stopped (SIGSTOP: stuck), under both ``record.on_error`` policies.
Each run: exit 4, one log line at once, the summary's counts add up (``rows`` = ``written`` +
``dropped`` + ``lost``, ``rows`` = ``cycles`` + ``stop_rows``), and the log written so far reads
back with the project's reader holding exactly ``written`` rows (ENOSPC) or at least them
(a killed writer cannot truncate its own file).

The tmpfs needs root (mount); without it these tests skip, saying so.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from conftest import BIN, ROOT, epneu_run
from epneu_rt.record import read_cycles

FREE_BYTES = 400_000      # left free on the tmpfs: fills after some thousand rows


@pytest.fixture
def full_disk(tmp_path):
    """A 2 MB tmpfs with only FREE_BYTES left (a filler file): the kernel answers ENOSPC."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
    try:
        st = os.statvfs(mnt)
        filler = st.f_bavail * st.f_frsize - FREE_BYTES
        with open(mnt / "filler", "wb") as fh:
            fh.write(b"\0" * filler)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _counts_add_up(s):
    r = s["record"]
    assert r["rows"] == r["written"] + r["dropped"] + r["lost"], r
    assert r["rows"] == s["timing"]["cycles"] + r["stop_rows"], (r, s["timing"]["cycles"])
    assert r["messages"] == r["written"]
    return r


def _failure_lines(stderr):
    return [ln for ln in stderr.splitlines() if "recording failed at t=" in ln]


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["safe", "continue"])
def test_disk_full(tmp_path, full_disk, policy):
    out, summ = full_disk / "run.mcap", tmp_path / "s.json"
    args = ["--fast", "--duration", "30", "--output", str(out), "--summary", str(summ)]
    if policy != "safe":                      # safe is the default
        args += ["--set", f"record.on_error={policy}"]
    r = epneu_run(*args, timeout=300)
    assert r.returncode == 4, r.stderr
    lines = _failure_lines(r.stderr)
    assert len(lines) == 1 and "ENOSPC" in lines[0] and f"record.on_error={policy}" in lines[0], r.stderr
    assert "RECORDING FAILED" in r.stdout and "Traceback" not in r.stderr
    s = json.loads(summ.read_text())
    rec = _counts_add_up(s)
    print(f"\n[record-failures] ENOSPC ({policy}): {s['timing']['cycles']} cycles, rows {rec['rows']} = "
          f"written {rec['written']} + dropped {rec['dropped']} + lost {rec['lost']}; "
          f"failure at t = {rec['failure']['t']} s")
    assert rec["lost"] > 0 and rec["written"] > 0 and "ENOSPC" in rec["error"] + rec["failure"]["reason"]
    assert rec["failure"]["policy"] == policy and rec["failure"]["t"] is not None
    if policy == "safe":
        # outputs to the safe value and the run ended, with the fault in the summary
        assert s["stop_reason"] == "record_failed"
        assert [f["kind"] for f in s["faults"]] == ["record_failed"]
        assert s["timing"]["cycles"] < 30000
    else:
        # still controlling to the end: every cycle ran, no fault
        assert s["stop_reason"] == "duration" and s["faults"] == []
        assert s["timing"]["cycles"] == 30000
        assert s["tracking"]["max_abs_sigma_after_tf"] is not None
    # the log so far: a clean cut after the last flush, exactly `written` rows
    log = read_cycles(str(out))
    assert log.truncated and len(log) == rec["written"]
    rep = subprocess.run([os.path.join(BIN, "epneu-report"), str(out), "--out", str(tmp_path / "rep")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert rep.returncode == 0, rep.stderr
    assert "truncated: yes" in rep.stdout and "no final safe write" in rep.stdout


def test_disk_already_full_at_start(tmp_path, full_disk):
    """Refused before the bench is opened: exit 2 naming the key (as for any unwritable path)."""
    with open(full_disk / "filler2", "wb") as fh:       # all but ~50 kB of the rest
        fh.write(b"\0" * (FREE_BYTES - 50_000))
    out = full_disk / "run.mcap"
    r = epneu_run("--fast", "--duration", "1", "--output", str(out), timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "record.path" in r.stderr and "no space" in r.stderr, r.stderr
    assert not out.exists()
    r = epneu_run("--fast", "--duration", "1", "--no-record", "--summary", str(full_disk / "s.json"), timeout=120)
    assert r.returncode == 2 and "--summary" in r.stderr and "no space" in r.stderr, r.stderr


def _writer_pid(daemon_pid, deadline):
    while time.monotonic() < deadline:
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{d}/cmdline", "rb") as fh:
                    cmd = fh.read()
            except (OSError, ValueError, IndexError):
                continue
            if ppid == daemon_pid and b"epneu_rt.record.writer" in cmd:
                return int(d)
        time.sleep(0.05)
    raise AssertionError("no writer process")


def _start_realtime(tmp_path, duration, *sets):
    out, summ = tmp_path / "rt.mcap", tmp_path / "s.json"
    cmd = [os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", str(duration),
           "--output", str(out), "--summary", str(summ)]
    for s in sets:
        cmd += ["--set", s]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 2000):
        time.sleep(0.05)
    assert out.exists(), "the run did not start recording"
    time.sleep(0.3)
    return p, out, summ


@pytest.mark.parametrize("policy", ["safe", pytest.param("continue", marks=pytest.mark.slow)])
def test_writer_killed_during_a_realtime_run(tmp_path, policy):
    duration = 30 if policy == "safe" else 3
    p, out, summ = _start_realtime(tmp_path, duration, f"record.on_error={policy}")
    wpid = _writer_pid(p.pid, time.monotonic() + 10)
    killed_at = time.time()
    os.kill(wpid, signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 4, stderr
    lines = _failure_lines(stderr)
    assert len(lines) == 1 and "died (killed by signal 9)" in lines[0], stderr
    s = json.loads(summ.read_text())
    rec = _counts_add_up(s)
    latency = rec["failure"]["unix"] - killed_at
    print(f"\n[record-failures] writer SIGKILL ({policy}): detected {latency * 1e3:.0f} ms after the kill; "
          f"{s['timing']['cycles']} cycles, rows {rec['rows']} = written {rec['written']} + dropped "
          f"{rec['dropped']} + lost {rec['lost']}")
    # the design bound is one check period (0.1 s of loop time); a generous bound here, as the
    # machine may be loaded (the figure is printed)
    assert 0.0 <= latency < 5.0
    assert rec["lost"] > 0
    if policy == "safe":
        assert s["stop_reason"] == "record_failed" and [f["kind"] for f in s["faults"]] == ["record_failed"]
        assert s["timing"]["loop_time_s"] < duration / 2
    else:
        assert s["stop_reason"] == "duration" and s["faults"] == []
    # what the writer had flushed reads back (a killed writer cannot cut its file cleanly: the
    # file holds at least the rows counted written, at most those that never reached it)
    log = read_cycles(str(out))
    assert log.truncated and rec["written"] <= len(log) <= rec["written"] + rec["lost"]


@pytest.mark.slow
def test_writer_stopped_is_found_stuck(tmp_path):
    """A writer that no longer takes rows (SIGSTOP: as a writer blocked on a hung disk): once
    the ring is full and its tail has not moved for STUCK_S, a recording failure."""
    p, out, summ = _start_realtime(tmp_path, 60, "record.queue_size=64")
    wpid = _writer_pid(p.pid, time.monotonic() + 10)
    os.kill(wpid, signal.SIGSTOP)
    try:
        stdout, stderr = p.communicate(timeout=120)
    finally:
        try:
            os.kill(wpid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert p.returncode == 4, stderr
    lines = _failure_lines(stderr)
    assert len(lines) == 1 and "stuck" in lines[0], stderr
    s = json.loads(summ.read_text())
    rec = _counts_add_up(s)
    assert s["stop_reason"] == "record_failed" and rec["dropped"] > 0 and rec["lost"] > 0
    assert s["timing"]["loop_time_s"] < 30
    log = read_cycles(str(out))
    assert log.truncated and rec["written"] <= len(log) <= rec["written"] + rec["lost"]

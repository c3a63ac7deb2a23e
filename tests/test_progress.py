"""Long fast runs show a progress bar on a terminal and nothing when stdout is not one;
realtime runs on a terminal print a status line every few seconds (issue 14 item 3)."""
import fcntl
import os
import pty
import struct
import subprocess
import tempfile
import termios

import pytest

from conftest import BIN, ROOT


def _run(on_tty: bool, duration="40"):
    args = [os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--fast", "--no-record",
            "--duration", duration, "--quiet"]
    if not on_tty:
        r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
        return r.returncode, r.stdout + r.stderr
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))   # a terminal has a size
    p = subprocess.Popen(args, cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:      # EIO: the child closed its end
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return p.wait(timeout=600), b"".join(chunks).decode(errors="replace")


def test_a_progress_bar_on_a_terminal():
    rc, text = _run(True)
    assert rc == 0, text
    assert "epneu-run --fast:" in text and "cycle/s" in text and "%|" in text


def test_nothing_when_stdout_is_not_a_terminal():
    rc, text = _run(False)
    assert rc == 0
    assert "epneu-run --fast:" not in text and "%|" not in text and "\r" not in text


def _run_realtime(on_tty: bool):
    with tempfile.TemporaryDirectory() as d:
        args = [os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml", "--duration", "6", "--quiet",
                "--set", "live.enabled=false", "--output", os.path.join(d, "run.mcap")]
        if not on_tty:
            r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
            return r.returncode, r.stdout + r.stderr
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
        p = subprocess.Popen(args, cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, close_fds=True)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        os.close(master)
        return p.wait(timeout=600), b"".join(chunks).decode(errors="replace")


@pytest.mark.slow
def test_a_realtime_run_on_a_terminal_prints_a_status_line():
    """Issue 14 item 3: every few seconds, one line with t, |sigma|, u, overruns, faults (from
    the writer process, which has the rows; here with the live view off)."""
    rc, text = _run_realtime(True)
    assert rc == 0, text
    lines = [ln for ln in text.splitlines() if ln.startswith("epneu-run: t = ")]
    assert lines, text
    import re
    m = re.match(r"epneu-run: t = (\d+\.\d) s  \|sigma\| = (\S+) mm  u = (\S+) V  overruns (\d+)  faults none$",
                 lines[0].strip())
    assert m, lines[0]
    assert 0.0 <= float(m.group(1)) <= 6.0 and float(m.group(2)) >= 0 and abs(float(m.group(3))) <= 10.0


@pytest.mark.slow
def test_no_status_line_when_stdout_is_not_a_terminal():
    rc, text = _run_realtime(False)
    assert rc == 0, text
    assert "epneu-run: t = " not in text

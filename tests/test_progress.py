"""Long fast runs show a progress bar on a terminal and nothing when stdout is not one."""
import fcntl
import os
import pty
import struct
import subprocess
import termios

from conftest import BIN, ROOT


def _run(on_tty: bool, duration="40"):
    args = [os.path.join(BIN, "epneu-run"), "--config", "configs/sim.yaml", "--fast", "--no-record",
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

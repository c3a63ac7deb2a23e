"""Inputs and outputs under attack (issue 25, items 6-8): outputs that are not regular files,
YAML alias bombs, sweep specs that would expand without bound or write outside their folder.

Device nodes are never used as targets here: a FIFO, or a symbolic link in ``tmp_path`` to a
device (only stat'ed by the code under test), stands for them. No test asserts a time: a
refusal that took minutes would fail on the subprocess's timeout, and the YAML walk's work is
asserted as a count of nodes."""
from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from conftest import BIN, ROOT, epneu_run
from epneu_rt.errors import ConfigError
from epneu_rt.runtime import outputs

TWIN = os.path.join(ROOT, "configs", "twin.yaml")


def _calibrate_cli(*args, timeout=300):
    exe = os.path.join(BIN, "epneu-calibrate")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "epneu_rt.calibrate"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _one_line(r, prog):
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith(f"{prog}:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


def _special_targets(tmp_path):
    """A FIFO, and a link to a character device, in tmp_path (what each must stay)."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    link = tmp_path / "null-link"
    os.symlink(os.devnull, link)
    return [(fifo, stat.S_ISFIFO, "a FIFO"), (link, stat.S_ISCHR, "a character device")]


def _unchanged(path, is_kind):
    assert is_kind(os.stat(path).st_mode), path       # still what it was (followed for the link)
    if path.name == "null-link":
        assert os.path.islink(path) and os.readlink(path) == os.devnull


# --- item 6: outputs that are not regular files ----------------------------------------------------
@pytest.mark.parametrize("flag", ["--output", "--summary"])
def test_calibrate_never_replaces_a_fifo_or_a_device(tmp_path, flag):
    # before: --output went through tmp + rename over whatever was there (a device node became a
    # regular file); --summary was opened after the whole experiment (a FIFO blocked there)
    for target, is_kind, words in _special_targets(tmp_path):
        out = tmp_path / "cal.yaml"
        args = ["--output", str(target)] if flag == "--output" else ["--output", str(out), "--summary", str(target)]
        r = _calibrate_cli("--config", TWIN, "--fast", *args, timeout=120)
        assert r.returncode == 2, (target, r.returncode, r.stderr)
        line = _one_line(r, "epneu-calibrate")
        assert line.startswith(f"epneu-calibrate: config error: {flag}: ") and words in line, line
        assert "calibration:" not in r.stderr     # found before the experiment: nothing ran
        assert not out.exists()
        _unchanged(target, is_kind)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo", "null-link"]   # no temporary file


def test_epneu_run_refuses_a_fifo_as_its_log_or_summary(tmp_path):
    # the same check (runtime/outputs.py) as epneu-calibrate's
    for target, is_kind, words in _special_targets(tmp_path):
        for args, key in ((["--output", str(target)], "record.path"), (["--no-record", "--summary", str(target)],
                                                                         "--summary")):
            r = epneu_run("--fast", "--duration", "0.1", "--quiet", *args)
            assert r.returncode == 2, r.stderr
            line = _one_line(r, "epneu-run")
            assert f" {key}: " in line and words in line, line
            _unchanged(target, is_kind)


def test_a_target_that_becomes_a_fifo_after_the_check_is_not_replaced(tmp_path):
    # the check before the experiment and the rename after it are minutes apart: checked again
    target = tmp_path / "cal.yaml"
    assert outputs.check_output("--output", str(target)) == str(target)
    os.mkfifo(target)
    with pytest.raises(ConfigError) as e:
        outputs.write_replacing("--output", str(target), "controller: {}\n")
    assert e.value.key == "--output" and "a FIFO" in e.value.problem
    assert stat.S_ISFIFO(os.stat(target).st_mode)
    assert [p.name for p in tmp_path.iterdir()] == ["cal.yaml"]   # the temporary file removed


def test_write_replacing_writes_whole_files_with_the_usual_mode(tmp_path):
    target = tmp_path / "cal.yaml"
    target.write_text("old\n")
    outputs.write_replacing("--output", str(target), "new\n")
    assert target.read_text() == "new\n"
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o666 & ~umask    # not mkstemp's 0600
    # a link to a regular file: the link is replaced, its target left alone
    other = tmp_path / "other.yaml"
    other.write_text("kept\n")
    link = tmp_path / "link.yaml"
    os.symlink(other, link)
    outputs.write_replacing("--output", str(link), "fresh\n")
    assert not os.path.islink(link) and link.read_text() == "fresh\n" and other.read_text() == "kept\n"


def test_check_output_refusals_name_the_key(tmp_path):
    for path, words in ((str(tmp_path), "is a directory"), ("", "must name a file"),
                        (str(tmp_path) + "/", "must name a file")):
        with pytest.raises(ConfigError) as e:
            outputs.check_output("--summary", path)
        assert e.value.key == "--summary" and words in e.value.problem
    with pytest.raises(ConfigError) as e:
        outputs.check_output("--summary", str(tmp_path / "x.json"), need_free=1 << 62)
    assert "no space" in e.value.problem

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


@pytest.mark.slow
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


# --- item 7: YAML alias bombs -----------------------------------------------------------------------
def _bomb(levels=8, width=10, flow=False):
    """~290 bytes that expand to width**levels values (10^8): each anchor a list of the last."""
    rows = ["a: &a [" + ",".join(["x"] * width) + "]"]
    names = "abcdefghijklmnop"[:levels]
    for prev, name in zip(names, names[1:]):
        rows.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * width) + "]")
    return "{" + ", ".join(rows) + "}" if flow else "\n".join(rows) + "\n"


def test_the_walk_visits_each_node_once_and_refuses_the_bomb():
    import yaml

    from epneu_rt import config

    text = _bomb()
    assert len(text) < 300
    node = yaml.compose(text, Loader=config._Loader)
    # the old walk followed every alias: 1.1e8 node visits (25-60 s); now each node once
    # (1 mapping, 8 keys, 8 lists and the 10 scalars of the first)
    assert config.check_nodes(node, limit=10**12) == 27
    with pytest.raises(config.TooLarge) as e:
        config.yaml_load(text)
    assert "expands to more than 100000 values" in e.value.describe()
    with pytest.raises(config.TooLarge) as e:          # an anchor used inside itself
        config.yaml_load("a: &a [1, *a]\n")
    assert e.value.recursive
    # shared values below the bound still load, and merge keys still work
    assert config.yaml_load("x: &x {a: 1}\ny: [*x, *x]\nz: {<<: *x, b: 2}\n") == \
        {"x": {"a": 1}, "y": [{"a": 1}, {"a": 1}], "z": {"a": 1, "b": 2}}
    with pytest.raises(config.DuplicateKey):           # duplicates still found (through an alias too)
        config.yaml_load("x: &x {a: 1, a: 2}\ny: *x\n")


def test_a_bomb_in_a_config_file_or_a_set_value_is_refused_at_once(tmp_path):
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(_bomb())
    r = epneu_run("--config", str(bomb), "--fast", timeout=120)
    assert r.returncode == 2
    line = _one_line(r, "epneu-run")
    assert "--config" in line and "expands to more than 100000 values" in line, line
    r = epneu_run("--fast", "--no-record", "--set", "controller.q=" + _bomb(flow=True), timeout=120)
    assert r.returncode == 2
    line = _one_line(r, "epneu-run")
    assert " controller.q: the --set value expands to more than" in line, line


def test_a_bomb_in_a_sweep_spec_or_its_base_is_refused_at_once(tmp_path, capsys):
    from epneu_rt import sweep

    spec = tmp_path / "bomb.yaml"
    spec.write_text(_bomb() + "collect: [tracking.max_abs_sigma_after_tf]\n")
    base = tmp_path / "base.yaml"
    base.write_text(_bomb())
    spec2 = tmp_path / "s.yaml"
    spec2.write_text("base: base.yaml\ncollect: [tracking.max_abs_sigma_after_tf]\n")
    for path, key in ((spec, "SPEC"), (spec2, "base")):
        assert sweep.main([str(path), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"epneu-sweep: {key}: ") and "expands to more than" in err[0], err


@pytest.mark.slow
def test_a_bomb_in_a_serve_start_set_value_is_refused_and_the_daemon_stays_idle(tmp_path):
    from test_serve import Daemon, request

    d = Daemon(tmp_path).start().wait_up()
    try:
        r = request(d.sock, {"request": "start", "set": ["controller.q=" + _bomb(flow=True)]})
        assert r["ok"] is False and "controller.q" in r["reason"] and "expands to more than" in r["reason"], r
        assert "\n" not in r["reason"]
        # the daemon did not sit in "arming": it is idle and starts the next experiment
        assert d.status()["state"] == "idle"
        r = request(d.sock, {"request": "start", "duration": 0.2})
        assert r["ok"] is True, r
    finally:
        d.stop()


# --- item 8: epneu-sweep's inputs -------------------------------------------------------------------
COLLECT = "collect: [tracking.max_abs_sigma_after_tf]\n"


def _sweep(tmp_path, capsys, spec_text, *extra, name="spec.yaml"):
    from epneu_rt import sweep

    p = tmp_path / name
    p.write_text(spec_text)
    code = sweep.main([str(p), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def _refused(code, err, key, *words):
    assert code == 2 and len(err) == 1, (code, err)
    assert err[0].startswith(f"epneu-sweep: {key}: "), err
    for w in words:
        assert w in err[0], err


def test_a_spec_or_base_that_is_a_device_a_fifo_or_huge_is_refused_unread(tmp_path, capsys):
    from epneu_rt import sweep

    zero = tmp_path / "zero.yaml"
    os.symlink("/dev/zero", zero)        # read from, never written
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)                      # reading it would block: refused before any read
    huge = tmp_path / "huge.yaml"
    with open(huge, "wb") as fh:         # sparse: 4 GiB announced by its size
        fh.truncate(4 << 30)
    for target, words in ((zero, "not a regular file"), (fifo, "not a regular file"), (huge, "larger than 1024 KiB")):
        assert sweep.main([str(target), "--out", str(tmp_path / "out")]) == 2
        _refused(2, capsys.readouterr().err.strip().splitlines(), "SPEC", words)
        code, err = _sweep(tmp_path, capsys, f"base: {target.name}\n" + COLLECT, "--out", str(tmp_path / "out"))
        _refused(code, err, "base", words)


def test_the_number_of_runs_is_bounded_before_anything_is_expanded(tmp_path, capsys, monkeypatch):
    from epneu_rt import config
    from epneu_rt.sweep import spec as spec_mod

    def never(*a, **k):
        raise AssertionError("expanded or built before the size check")

    monkeypatch.setattr(spec_mod, "draw_samples", never)
    monkeypatch.setattr(spec_mod, "expand", never)
    monkeypatch.setattr(config, "load", never)      # check() builds one configuration per grid value
    out = str(tmp_path / "out")
    draws = "draws: {n: 1e7, keys: {sensors.seed: {dist: integers, low: 0, high: 1000}}}\n"
    code, err = _sweep(tmp_path, capsys, draws + COLLECT, "--out", out)
    _refused(code, err, "draws.n", "10000000 runs", "above max_runs = 10000", "up to 100000")
    grid = ("grid:\n  controller.tf: [" + ", ".join(f"{2 + i / 1000:.3f}" for i in range(1000)) + "]\n"
            "  sensors.seed: [" + ", ".join(str(i) for i in range(1000)) + "]\n")
    code, err = _sweep(tmp_path, capsys, grid + COLLECT, "--out", out)
    _refused(code, err, "grid", "1000 x 1000 grid = 1000000 runs", "above max_runs = 10000")
    both = "grid: {controller.tf: [2.0, 3.0, 4.0]}\ndraws: {n: 4, keys: {sensors.seed: {dist: integers, low: 0, high: 9}}}\n"
    code, err = _sweep(tmp_path, capsys, both + "max_runs: 11\n" + COLLECT, "--out", out)
    _refused(code, err, "grid", "3 grid points x draws.n 4 = 12 runs", "above max_runs = 11")
    code, err = _sweep(tmp_path, capsys, both + "max_runs: 100001\n" + COLLECT, "--out", out)
    _refused(code, err, "max_runs", "less than or equal to 100000")
    monkeypatch.undo()
    # at the limit it loads, and expands to exactly what was counted
    p = tmp_path / "ok.yaml"
    p.write_text(both + "max_runs: 12\n" + COLLECT)
    ls = spec_mod.load(str(p))
    assert spec_mod.count_runs(ls.spec) == len(spec_mod.expand(ls)) == 12
    assert not os.path.exists(out)


@pytest.mark.parametrize("name", ["../../../../tmp/x", "..", "a/b", "/tmp/x", ".", "x\ty", ""])
def test_a_name_is_one_folder_inside_runs_sweeps(tmp_path, capsys, monkeypatch, name):
    import json
    monkeypatch.chdir(tmp_path)
    code, err = _sweep(tmp_path, capsys, f"name: {json.dumps(name)}\n" + COLLECT)
    _refused(code, err, "name")
    assert sorted(os.listdir(tmp_path)) == ["spec.yaml"]       # no folder made anywhere
    # the default name (the file's stem) is checked the same way
    assert folder_ok("ok-name_1.2") and not folder_ok("..")


def folder_ok(name):
    from epneu_rt.sweep.spec import folder_name_problem
    return folder_name_problem(name) is None


SECRET = "root:$6$SeCrEtHaSh$Zq9:19000:0:99999:7:::\ndaemon:*:19000:0:99999:7:::\n"


@pytest.mark.parametrize("content", [SECRET, "SeCrEtHaSh: {a: 1}\n", "\tSeCrEtHaSh [\n", "SeCrEtHaSh\n",
                                     "loop: {rate_hz: 1000}\nSeCrEtHaSh: 1\n", "- SeCrEtHaSh\n"])
def test_a_base_that_is_not_a_configuration_is_never_echoed(tmp_path, capsys, content):
    # before: `base: ../../etc/shadow` -> "overrides: root:$6$...:7::: unknown key"
    secret = tmp_path / "etc" / "shadow"
    secret.parent.mkdir()
    secret.write_text(content)
    (tmp_path / "sweeps").mkdir()
    code, err = _sweep(tmp_path / "sweeps", capsys, "base: ../etc/shadow\n" + COLLECT, "--out", str(tmp_path / "o"))
    _refused(code, err, "base", "etc/shadow")
    assert not any(w in err[0] for w in ("SeCrEt", "Zq9", "19000", "daemon")), err


def test_a_bomb_in_an_emulator_bus_option_is_refused_at_once():
    exe = os.path.join(BIN, "epneu-emulator")
    for value, words in ((_bomb(flow=True), "the value expands to more than 100000 values"),
                         ("{a: 1, a: 2}", "not valid YAML (duplicate key a")):
        r = subprocess.run([exe, "--bus-option", f"receive_own_messages={value}", "--duration", "0.1"],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 2, r.stderr
        line = _one_line(r, "epneu-emulator")
        assert line.startswith("epneu-emulator: --bus-option receive_own_messages: ") and words in line, line


def test_a_fifo_among_the_sweeps_outputs_is_refused_before_any_run(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / "table.md")          # the sweep would block on it after every run
    code, err = _sweep(tmp_path, capsys, "overrides: {loop.duration: 0.1}\n" + COLLECT, "--out", str(out))
    _refused(code, err, "--out", "table.md is a FIFO, not a regular file")
    assert sorted(os.listdir(out)) == ["table.md"] and stat.S_ISFIFO(os.stat(out / "table.md").st_mode)

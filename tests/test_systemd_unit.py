"""systemd/epneu-rt.service: the keys the daemon relies on, a sandbox that keeps SocketCAN and
SCHED_FIFO working, and `systemd-analyze verify` where the tool exists."""
from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "epneu-rt.service"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> every value in order (systemd allows repeated keys; '' resets lists)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    logical = ""
    for raw in text.splitlines():
        line = raw.rstrip()
        if not logical and (not line.strip() or line.lstrip()[0] in "#;"):
            continue
        if line.endswith("\\"):
            logical += line[:-1] + " "
            continue
        line, logical = logical + line, ""
        m = re.fullmatch(r"\[([^\]]+)\]", line.strip())
        if m:
            section = m.group(1)
            out.setdefault(section, {})
            continue
        assert section is not None, f"key outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {line!r}"
        out[section].setdefault(key.strip(), []).append(value.strip())
    return out


@pytest.fixture(scope="module")
def unit():
    return parse_unit(UNIT.read_text())


def last(unit, section, key):
    vals = unit.get(section, {}).get(key)
    return vals[-1] if vals else None


def words(unit, section, key):
    """A list-valued setting after systemd's rules: '' resets, entries accumulate."""
    acc: list[str] = []
    for v in unit.get(section, {}).get(key, []):
        acc = [] if v == "" else acc + v.split()
    return acc


def yes(v):
    return v is not None and v.lower() in ("1", "yes", "true", "on")


def seconds(v: str) -> float:
    total = 0.0
    for num, unit in re.findall(r"([\d.]+)\s*(ms|min|s|h|us)?", v):
        total += float(num) * {"us": 1e-6, "ms": 1e-3, "s": 1.0, None: 1.0, "": 1.0, "min": 60.0, "h": 3600.0}[unit]
    return total


def test_notify_and_watchdog(unit):
    s = "Service"
    assert last(unit, s, "Type") == "notify"
    assert last(unit, s, "NotifyAccess") == "main"  # only the main PID (the loop's process) may ping
    wd = seconds(last(unit, s, "WatchdogSec"))
    # a ping every WatchdogSec/2 from a 1 kHz loop: far above a cycle, short enough to matter
    assert 0.5 <= wd <= 30, wd
    assert last(unit, s, "Restart") in ("on-abnormal", "on-failure", "on-watchdog", "always")
    assert last(unit, s, "RestartSec")
    assert last(unit, "Unit", "StartLimitBurst") and last(unit, "Unit", "StartLimitIntervalSec")
    assert last(unit, s, "TimeoutStopSec")


def test_execstart_runs_the_entry_point_with_the_system_config(unit):
    argv = last(unit, "Service", "ExecStart").split()
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert os.path.basename(argv[0]) in scripts and os.path.basename(argv[0]) == "epneu-run"
    assert not argv[0].startswith(("-", "@", "+", "!")), "main process must run sandboxed, unprefixed"
    assert os.path.isabs(argv[0])
    assert argv[1:3] == ["--config", "/etc/epneu-rt/bench.yaml"]
    # a service runs until stopped: --duration 0 overrides loop.duration (default 10 s)
    assert "--duration" in argv and float(argv[argv.index("--duration") + 1]) == 0
    # the daemon as a bench service, its control socket in the unit's runtime directory
    assert "--serve" in argv
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    assert "serve.socket=/run/epneu-rt/control.sock" in sets


def test_control_socket_directory(unit):
    s = "Service"
    assert last(unit, s, "RuntimeDirectory") == "epneu-rt"
    mode = int(last(unit, s, "RuntimeDirectoryMode"), 8)
    assert mode & 0o070 == 0o050 and mode & 0o007 == 0   # the group may enter (0660 socket), others not
    assert last(unit, s, "Group") == "epneu"


def test_restart_policy_matches_the_exit_codes(unit):
    from epneu_rt import cli
    s = "Service"
    assert last(unit, s, "Restart") == "on-abnormal"  # signals, watchdog, timeouts
    assert words(unit, s, "RestartForceExitStatus") == [str(cli.EXIT_ERROR)]
    assert set(words(unit, s, "RestartPreventExitStatus")) == {str(cli.EXIT_CONFIG), str(cli.EXIT_FAULT)}


def test_real_time_limits(unit):
    s = "Service"
    assert last(unit, s, "CPUSchedulingPolicy") in ("other", "fifo", "rr")
    assert last(unit, s, "LimitRTPRIO") in ("99", "infinity")
    assert last(unit, s, "LimitMEMLOCK") == "infinity"
    assert not yes(last(unit, s, "RestrictRealtime")), "RestrictRealtime= forbids SCHED_FIFO"


def test_unprivileged_user_with_only_the_needed_capabilities(unit):
    s = "Service"
    assert last(unit, s, "User") not in (None, "", "root", "0") or yes(last(unit, s, "DynamicUser"))
    ambient = set(words(unit, s, "AmbientCapabilities"))
    assert {"CAP_SYS_NICE", "CAP_IPC_LOCK"} <= ambient
    bounding = set(words(unit, s, "CapabilityBoundingSet"))
    assert bounding == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}, bounding
    assert "CAP_NET_ADMIN" not in ambient  # the bus is brought up outside the daemon
    assert yes(last(unit, s, "NoNewPrivileges"))


def test_sandbox_keeps_socketcan(unit):
    s = "Service"
    fams = words(unit, s, "RestrictAddressFamilies")
    assert fams and not fams[0].startswith("~"), "must be an allow-list"
    assert {"AF_CAN", "AF_NETLINK", "AF_UNIX"} <= set(fams)
    assert not yes(last(unit, s, "PrivateNetwork")), "CAN interfaces are network devices"
    assert not last(unit, s, "NetworkNamespacePath")
    for key in ("ProtectSystem", "ProtectHome", "PrivateTmp", "ProtectKernelModules"):
        assert last(unit, s, key) not in (None, "no", "false"), key
    filt = words(unit, s, "SystemCallFilter")
    if filt:
        # sched_setscheduler lives in @resources, mlockall in @memlock; both are in @system-service
        assert not filt[0].startswith("~") and ("@system-service" in filt or {"@resources", "@memlock"} <= set(filt))
        denied = set(w.lstrip("~") for v in unit[s]["SystemCallFilter"] if v.startswith("~") for w in v.split())
        assert not denied & {"@resources", "@memlock", "sched_setscheduler", "mlockall"}, denied


def test_writable_dirs(unit):
    s = "Service"
    assert last(unit, s, "StateDirectory") == "epneu-rt"
    assert last(unit, s, "LogsDirectory") == "epneu-rt"
    assert last(unit, s, "WorkingDirectory") == "/var/lib/epneu-rt"


def test_install_section(unit):
    assert "multi-user.target" in words(unit, "Install", "WantedBy")


def test_readme_describes_install_and_watchdog():
    text = (ROOT / "systemd" / "README.md").read_text()
    for needle in ("useradd", "/etc/epneu-rt/bench.yaml", "journalctl", "WatchdogSec", "loop: {duration: 0}",
                   "epneu-ctl start", "epneu-ctl stop", "epneu-ctl reset", "usermod -aG epneu"):
        assert needle in text, needle


# --- systemd-analyze verify ---------------------------------------------------------
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)")
def test_systemd_analyze_verify(tmp_path):
    """verify also checks that ExecStart's program exists and is executable. The unit names the
    install location (/opt/epneu-rt/.venv/...), which this checkout does not have, so a copy
    whose only change is that path -> an executable stub is verified; every other line is the
    unit's own. Any warning (unknown key, bad value) fails the test, not only a non-zero exit."""
    text = UNIT.read_text()
    exe = parse_unit(text)["Service"]["ExecStart"][-1].split()[0]
    stub = tmp_path / "bin" / "epneu-run"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(stub.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    copy = tmp_path / "epneu-rt.service"
    copy.write_text(text.replace(exe, str(stub)))
    assert text.count(exe) >= 1
    proc = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", str(copy)],
                          capture_output=True, text=True, timeout=60)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0 and re.search(r"Failed to (initialize|set up) manager|Operation not permitted|"
                                          r"No such file or directory.*(cgroup|/run/systemd)", out) \
            and "epneu-rt.service" not in out:
        pytest.skip(f"systemd-analyze verify cannot run in this environment: {out[:300]}")
    assert proc.returncode == 0 and not out, out

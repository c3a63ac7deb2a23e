"""The compiled hot path (setup.py, Cython) against its pure-Python source.

The ``.py`` files are the source of truth; the extensions are the same code typed
by the ``.pxd`` files beside them. These tests hold the two to the same numbers,
bit for bit, on whole closed-loop runs through ``epneu-run``, and check that an
extension older than its source is never run.
"""
from __future__ import annotations

import importlib.machinery
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from epneu_rt import _build
from epneu_rt.record import read_cycles

ROOT = Path(__file__).resolve().parents[1]
HOT = ["hal.base", "hal.sim", "epneu_rt.sim.plant", "epneu_rt.sim.sensors", "epneu_rt.sim.world", "epneu_rt.sim.wrapper",
       "epneu_rt.sim.delay", "epneu_rt.sim.load", "epneu_rt.runtime.supervisor", "epneu_rt.control.estimators", "epneu_rt.control.kalman",
       "epneu_rt.control.controller", "epneu_rt.control.cascade", "epneu_rt.control.shaping", "epneu_rt.control.model", "epneu_rt.control.design", "epneu_rt.control.reference",
       "epneu_rt.runtime.metrics", "epneu_rt.runtime.clocks", "epneu_rt.runtime.loop", "epneu_rt.nominal",
       "epneu_rt.record.producer"]
TIMING_FIELDS = {"compute_us", "wakeup_us"}   # wall-clock figures: differ between any two runs


def test_setup_compiles_the_modules_these_tests_cover():
    import re

    src = (ROOT / "setup.py").read_text()
    listed = re.search(r"HOT_MODULES = \[(.*?)\]", src, re.S).group(1)
    assert sorted(re.findall(r'"([\w.]+)"', listed)) == sorted(HOT)


@pytest.mark.skipif(_build.pure_requested(), reason="EPNEU_PURE_PYTHON set: the pure source is under test")
def test_the_installed_hot_path_is_compiled():
    """The README's install compiles the hot path; a failed build shows here, with why."""
    import importlib

    for mod in HOT:
        importlib.import_module(mod)
    st = _build.status()
    assert st["compiled"], f"hot path not compiled: {st['reason']}"
    for mod in HOT:
        f = sys.modules[mod].__file__
        assert f.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES)), (mod, f)
        assert st["modules"][mod] == "compiled"


def _run(tmp: Path, name: str, pure: bool, sets: list[str], config: str = "configs/ideal.yaml") -> tuple[dict, list[dict]]:
    env = dict(os.environ)
    env.pop(_build.PURE_ENV, None)
    if pure:
        env[_build.PURE_ENV] = "1"
    out = tmp / f"{name}-{'pure' if pure else 'compiled'}"
    if not pure:
        # the compiled build is this process's own (the test fails first when it is not): the
        # run in process through the session, as the console script runs it; only the pure
        # build needs a process of its own (EPNEU_PURE_PYTHON is read at the first import)
        from epneu_rt import session
        opts = session.command_line_sets(duration=3.0, fast=True, output=f"{out}.mcap")
        s = session.run_experiment(session.ConfigSource((str(ROOT / config),), (*opts, *sets)).load())
        assert s.exit_code() in (0, 3), s.problem()
        log = read_cycles(f"{out}.mcap")
        return s.to_json(), [dict(zip(log.names, r)) for r in log.data.tolist()]
    cmd = [sys.executable, "-m", "epneu_rt.cli", "--config", str(ROOT / config), "--fast",
           "--duration", "3", "--quiet", "--output", f"{out}.mcap", "--summary", f"{out}.json"]
    for s in sets:
        cmd += ["--set", s]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert p.returncode in (0, 3), p.stderr[-2000:]
    summary = json.loads(Path(f"{out}.json").read_text())
    log = read_cycles(f"{out}.mcap")       # exact float64 values, as the loop computed them
    rows = [dict(zip(log.names, r)) for r in log.data.tolist()]
    return summary, rows


CASES = {
    # the paper's scenario, ideal plant: bench sensors, Levant differentiator, ISMC with the 2-DOF gain
    "default": [],
    # [18]'s controller, a smooth step, ideal sensors (exact states)
    "ism_sign": ["controller.kind=ism_sign", "sensors.ideal=true",
                 "reference={kind: smooth_step, start_value: 0.0, end_value: 0.03, start: 0.2, duration: 1.5}"],
    # a pure-Python estimator (Kalman) inside the compiled controller; the paper's Psi form
    "kalman": ["controller.estimator=kalman"],
    # a fault mid-run: the supervisor's path and the safe state
    "fault": ["sim.faults=[{kind: spike, start: 1.5, duration: 0.01, value: 0.01}]"],
    # the main job (the bench twin: friction, valve, delayed link; Kalman filter, compensation)
    "twin": [],
    # ... with a 100 ms stall: the link's gap and the estimator's resync
    "twin_stall": ["sim.faults=[{kind: stall, start: 1.5, duration: 0.1}]"],
    # the force cascade on the twin (configs/twin-cascade.yaml's loops) with every path on: the
    # prediction, the force integral, the friction flip at the reversal (1.57 s), a stall
    "cascade": ["controller.kind=force_cascade", "controller.kalman.r_pressure=300.0",
                "controller.cascade={position_pole_hz: 7.0, predict_s: 0.003, force_integral_hz: 1.0, stick_velocity: 0.002}",
                "controller.compensation={valve_offset: 0.0, valve_dead_zone: 0.0, coulomb_friction: 59.5, "
                "static_friction: 89.7}", "sim.faults=[{kind: stall, start: 1.5, duration: 0.1}]"],
    # the cascade's breakaway pulse (docs/control.md, "Round 4"): the constant reference's
    # sticks as the desired motion comes to rest fire it
    "cascade_pulse": ["controller.kind=force_cascade", "controller.kalman.r_pressure=300.0",
                      "controller.cascade={position_pole_hz: 7.0, stick_velocity: 0.002, breakaway_pulse_s: 0.003}",
                      "controller.compensation={valve_offset: 0.0, valve_dead_zone: 0.0, coulomb_friction: 59.5, "
                      "static_friction: 89.7}", "reference={kind: constant, value: 0.04}"],
    # the cascade's rate-limited approach to the breakaway (docs/control.md, "Round 5") on the main job
    "cascade_rate_limit": ["controller.cascade.breakaway_rate_limit=500.0"],
    # the measured load force (docs/control.md, "Round 6a") with the load cell's noise, on the main job
    "cascade_load_cell": ["controller.cascade.load_force=measured", "sensors.load_force_noise=2.0"],
    # the notch on the force error at the load cylinder's mode (docs/control.md, "Round 6c")
    "cascade_notch": ["controller.cascade.notch_hz=30.1"],
}
CONFIGS = {"twin": "configs/sim.yaml", "twin_stall": "configs/sim.yaml",
           "cascade": "configs/sim.yaml", "cascade_pulse": "configs/sim.yaml",
           "cascade_rate_limit": "configs/sim.yaml", "cascade_load_cell": "configs/sim.yaml",
           "cascade_notch": "configs/sim.yaml"}   # the rest: configs/ideal.yaml


@pytest.mark.skipif(_build.pure_requested(), reason="EPNEU_PURE_PYTHON set: nothing compiled to compare")
# the default case in the default run; every other case (the twin, the stall, Kalman, the fault,
# [18], the cascade) with the slow ones (a pure-Python run each)
@pytest.mark.parametrize("case", [c if c == "default" else pytest.param(c, marks=pytest.mark.slow)
                                  for c in sorted(CASES)])
def test_compiled_and_pure_runs_are_bit_identical(tmp_path, case):
    if not _build.compiled():
        pytest.fail(f"hot path not compiled ({_build.status()['reason']}): nothing to compare")
    config = CONFIGS.get(case, "configs/ideal.yaml")
    s_c, rows_c = _run(tmp_path, case, False, CASES[case], config)
    s_p, rows_p = _run(tmp_path, case, True, CASES[case], config)
    assert s_c["build"]["compiled"] and not s_p["build"]["compiled"]
    # 3000 cycles and the final safe write; the stall's 100 periods run no cycle
    assert len(rows_c) == len(rows_p) == (2901 if case in ("twin_stall", "cascade") else 3001)
    for rc, rp in zip(rows_c, rows_p):
        for k in rc:
            if k not in TIMING_FIELDS:
                assert rc[k] == rp[k] or (rc[k] != rc[k] and rp[k] != rp[k]), (case, rc["t"], k, rc[k], rp[k])
    assert s_c["tracking"] == s_p["tracking"]
    assert s_c["control"] == s_p["control"]
    assert [(f["t"], f["kind"]) for f in s_c["faults"]] == [(f["t"], f["kind"]) for f in s_p["faults"]]
    if case == "fault":
        assert s_c["faults"] and s_c["faults"][0]["kind"] == "position_jump"


def _copy_tree(dst: Path) -> None:
    for pkg in ("epneu_rt", "hal"):
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.c"))


def _status_in(tree: Path, extra_env: dict | None = None) -> dict:
    code = ("import json, sys, epneu_rt.control.controller, epneu_rt.sim.world, hal.sim, epneu_rt._build as b; "
            "print(json.dumps({'status': b.status(), 'files': {m: sys.modules[m].__file__ "
            "for m in ('epneu_rt.control.controller', 'epneu_rt.sim.plant', 'hal.base')}}))")
    env = {k: v for k, v in os.environ.items() if k != _build.PURE_ENV}
    env["PYTHONPATH"] = str(tree)
    env.update(extra_env or {})
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tree, env=env, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(_build.pure_requested(), reason="EPNEU_PURE_PYTHON set")
def test_an_extension_older_than_its_source_is_never_run(tmp_path):
    if not _build.compiled():
        pytest.fail(f"hot path not compiled ({_build.status()['reason']})")
    _copy_tree(tmp_path)
    fresh = _status_in(tmp_path)
    assert fresh["status"]["compiled"], fresh
    assert all(str(tmp_path) in f and not f.endswith(".py") for f in fresh["files"].values()), fresh

    # "off" spelled out is not a request
    assert _status_in(tmp_path, {_build.PURE_ENV: "false"})["status"]["compiled"]

    # asked for: every hot module from its source
    asked = _status_in(tmp_path, {_build.PURE_ENV: "1"})
    assert not asked["status"]["compiled"] and _build.PURE_ENV in asked["status"]["reason"]
    assert all(f.endswith(".py") for f in asked["files"].values()), asked

    # one source edited after the build: all of them run pure (they share C types), with the reason
    ctl = tmp_path / "epneu_rt" / "control" / "controller.py"
    ctl.write_text(ctl.read_text() + "\n# edited after the build\n")
    stale = _status_in(tmp_path)
    assert not stale["status"]["compiled"]
    assert "epneu_rt.control.controller" in stale["status"]["reason"] and "changed" in stale["status"]["reason"]
    assert all(f.endswith(".py") for f in stale["files"].values()), stale
    assert stale["status"]["modules"]["epneu_rt.sim.plant"] == "pure"


def test_pure_source_runs_without_the_extensions(tmp_path):
    """The fallback of an install without a compiler: the .py alone, no manifest."""
    for pkg in ("epneu_rt", "hal"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "*.c", "*.so", "*.pyd", "_compiled.json"))
    st = _status_in(tmp_path)
    assert not st["status"]["compiled"] and "no compiled build" in st["status"]["reason"]
    assert all(f.endswith(".py") for f in st["files"].values())

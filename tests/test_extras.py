"""The daemon's own dependencies are enough to run it, and a command that needs an extra
(pyproject's [sweep], [report], [live]) says which in one line when it is missing (issue 28
item 7). A missing package is simulated for the real console scripts and every process they
start: a sitecustomize.py on PYTHONPATH puts a finder first on sys.meta_path that refuses
the named top-level packages (as if not installed: ModuleNotFoundError)."""
from __future__ import annotations

import os
import subprocess
import textwrap
import tomllib

import pytest

from conftest import BIN, ROOT

STUDY_PACKAGES = "dask,distributed,pyarrow,matplotlib,foxglove"

SITECUSTOMIZE = textwrap.dedent('''
    import os, sys
    from importlib.abc import MetaPathFinder

    _BLOCKED = set(filter(None, os.environ.get("EPNEU_TEST_NOT_INSTALLED", "").split(",")))

    class _NotInstalled(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in _BLOCKED:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, _NotInstalled())
''')


@pytest.fixture
def without(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)

    def run(missing: str, exe: str, *args, timeout=120):
        env = dict(os.environ, PYTHONPATH=str(site), EPNEU_TEST_NOT_INSTALLED=missing)
        return subprocess.run([os.path.join(BIN, exe), *args], capture_output=True, text=True, timeout=timeout,
                              cwd=tmp_path, env=env)
    return run


def _line(r, prog):
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith(f"{prog}:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_the_simulation_hides_a_package(without):
    r = subprocess.run([os.path.join(BIN, "python"), "-c", "import matplotlib"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr    # installed here ([test] pulls every extra) ...
    r = without("matplotlib", "python", "-c", "import matplotlib")
    assert r.returncode != 0 and "No module named 'matplotlib'" in r.stderr   # ... hidden by the finder


def test_the_daemon_runs_with_none_of_the_extras(without, tmp_path):
    r = without(STUDY_PACKAGES, "epneu-run", "--config", os.path.join(ROOT, "configs", "sim.yaml"), "--fast",
                "--duration", "0.2", "--output", str(tmp_path / "run.mcap"), "--summary", str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "run.mcap").stat().st_size > 0 and (tmp_path / "s.json").exists()
    r = without(STUDY_PACKAGES, "epneu-ctl", "--help")
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("missing", ["dask", "distributed", "pyarrow", "matplotlib"])
def test_epneu_sweep_names_its_extra(without, missing):
    r = without(missing, "epneu-sweep", os.path.join(ROOT, "specs", "eight-cases.yaml"))
    assert r.returncode == 2
    assert _line(r, "epneu-sweep") == (f"epneu-sweep: epneu-sweep needs the [sweep] extra ({missing} is not "
                                       f"installed): pip install 'epneu-rt[sweep]'")


def test_epneu_sweep_without_figures_needs_no_matplotlib(without, tmp_path):
    r = without("matplotlib", "epneu-sweep", str(tmp_path / "absent.yaml"), "--no-figures")
    assert r.returncode == 2 and "SPEC: cannot read" in _line(r, "epneu-sweep")   # past the check


def test_epneu_report_names_its_extra(without, tmp_path):
    r = without("matplotlib", "epneu-report", str(tmp_path / "run.mcap"))
    assert r.returncode == 2
    assert _line(r, "epneu-report") == ("epneu-report: epneu-report needs the [report] extra (matplotlib is not "
                                        "installed): pip install 'epneu-rt[report]'")


@pytest.mark.slow
def test_an_explicit_live_view_needs_its_extra_and_auto_warns(without, tmp_path):
    sim = os.path.join(ROOT, "configs", "sim.yaml")
    r = without("foxglove", "epneu-run", "--config", sim, "--fast", "--duration", "0.1", "--set", "live.enabled=true",
                "--set", "live.port=0", "--output", str(tmp_path / "a.mcap"))
    assert r.returncode == 2
    assert _line(r, "epneu-run") == ("epneu-run: config error: live.enabled: true needs the [live] extra "
                                     "(foxglove-sdk is not installed): pip install 'epneu-rt[live]'")
    # auto in a realtime run that records: the run records as usual, one warning names the extra
    # (a piston held at rest, no load, overruns counted: a loaded machine's late cycles cannot fault it)
    r = without("foxglove", "epneu-run", "--duration", "0.3", "--set", "live.port=0",
                "--set", "reference={kind: constant, value: 0.0}", "--set", "disturbance=[]",
                "--set", "loop.overrun_policy=count", "--set", "loop.priority=0", "--set", "loop.lock_memory=false",
                "--output", str(tmp_path / "b.mcap"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "b.mcap").stat().st_size > 0
    warn = [ln for ln in r.stderr.splitlines() if "live view off" in ln]
    assert len(warn) == 1 and "pip install 'epneu-rt[live]'" in warn[0], r.stderr[-3000:]


def test_the_daemons_dependencies_hold_no_study_stack():
    meta = tomllib.loads(open(os.path.join(ROOT, "pyproject.toml"), encoding="utf-8").read())["project"]
    names = [d.split(">")[0].split("[")[0].split("=")[0].strip().lower() for d in meta["dependencies"]]
    assert len(names) == len(set(names)), names                     # nothing listed twice
    assert not {"dask", "pyarrow", "matplotlib", "foxglove-sdk", "msgpack"} & set(names), names
    extras = meta["optional-dependencies"]
    assert {"sweep", "report", "live", "test"} <= set(extras)
    assert "epneu-rt[sweep,report,live]" in extras["test"]            # the README's '.[test]' pulls all

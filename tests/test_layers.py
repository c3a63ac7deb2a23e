"""The layer contract (pyproject's [tool.importlinter], docs/architecture.md) holds, and it
fails on a wrong-way import (checked on a copy of the tree with one bad import added)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = os.path.join(os.path.dirname(sys.executable), "lint-imports")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run([LINT, "--config", str(tree / "pyproject.toml"), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


def _copy(dst: Path) -> None:
    for pkg in ("epneu_rt", "hal"):
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.c", "*.so"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")


def test_the_layer_contract_holds():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def test_a_wrong_way_import_breaks_it(tmp_path):
    _copy(tmp_path)
    assert _lint(tmp_path).returncode == 0
    base = tmp_path / "hal" / "base.py"
    base.write_text(base.read_text() + "\nfrom epneu_rt.control import model  # noqa: the wrong way\n")
    ctl = tmp_path / "epneu_rt" / "control" / "reference.py"
    ctl.write_text(ctl.read_text() + "\nfrom epneu_rt.runtime import metrics  # noqa: upward\n")
    r = _lint(tmp_path)
    assert r.returncode != 0
    assert "hal imports nothing from epneu_rt BROKEN" in r.stdout
    assert "epneu_rt.control.reference -> epneu_rt.runtime.metrics" in r.stdout

import os
import subprocess
import sys

import pytest

import epneu_rt  # noqa: F401  chooses the compiled or pure build before any test imports hal

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)


def epneu_run(*args, timeout=120, **kw):
    """Run the installed epneu-run console script; returns CompletedProcess."""
    exe = os.path.join(BIN, "epneu-run")
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kw)


@pytest.fixture
def run_cli():
    return epneu_run

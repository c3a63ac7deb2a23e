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


@pytest.fixture
def epneu_run_here(capsys, caplog, monkeypatch):
    """``epneu_run`` in this process: ``epneu-run ARGS`` through ``cli.main`` (what the console
    script calls, then exits with), for tests that gain nothing from a process of their own.
    Returns a ``subprocess.CompletedProcess`` (returncode, stdout, stderr); the daemon's log
    records go into stderr as the console script prints them (INFO and up, WARNING and up
    with ``--quiet``), after what was printed there. Runs in the checkout, as ``epneu_run``."""
    import logging

    from epneu_rt import cli

    def run(*args):
        monkeypatch.chdir(ROOT)
        capsys.readouterr()
        caplog.clear()
        level = logging.WARNING if "--quiet" in args else logging.INFO
        with caplog.at_level(level, logger="epneu_rt"):
            code = cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        logged = "".join(f"{r.levelname} {r.name}: {r.getMessage()}\n" for r in caplog.records if r.levelno >= level)
        return subprocess.CompletedProcess(["epneu-run", *args], code, out, err + logged)

    return run

"""Every research tool starts from research/ (its own paths, the project's configs), and the
output-feedback study finds the estimators that exist only as study code in research/estimators/."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESEARCH = os.path.join(ROOT, "research")
TOOLS = ["twin-probe", "twin-search", "twin-table", "study-output-feedback", "calibration-table", "calibration-compare"]


def _run(*args):
    # from another folder: nothing may rely on the working directory being the repository
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300, cwd="/")


@pytest.mark.parametrize("tool", TOOLS)
def test_each_tool_starts_from_research(tool):
    r = _run(os.path.join(RESEARCH, tool), "--help")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage:" in r.stdout


def test_the_study_lists_the_candidates_built_from_research_estimators():
    r = _run(os.path.join(RESEARCH, "study-output-feedback"), "--list")
    assert r.returncode == 0, r.stderr[-2000:]
    names = {line.split()[0] for line in r.stdout.splitlines() if line.strip()}
    assert {"kalman_input", "pressure_accel"} <= names, names


def test_nothing_is_left_at_the_old_places():
    for tool in TOOLS:
        assert not os.path.exists(os.path.join(ROOT, "scripts", tool)), tool
    assert not os.path.exists(os.path.join(ROOT, "studies"))

"""research/twin-probe --slip (research/notes/twin-attempts.md, "Second attempt"): on the twin, open loop and
without load, the first slip after breakaway is a creep of µm when the pneumatic force rises
slowly and a jump of the order of 2 (F_s - F_c) / k_air ≈ 0.9 mm when it rises at a few
hundred N/s - the cause of the ~1 mm stick-slip limit cycle of the closed loop, which ramps
the force at ≈ 500 N/s while the carriage is stuck. The real script, in a subprocess, on
configs/twin.yaml's plant."""
import os
import subprocess
import sys

# research/ is not a package and has no conftest.py here (tests/ imports its own `conftest` by
# name): the paths from this file
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESEARCH = os.path.join(ROOT, "research")


def _slip_rows():
    r = subprocess.run([sys.executable, os.path.join(RESEARCH, "twin-probe"), "--slip"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = []
    for line in r.stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0].replace(".", "").isdigit():
            rows.append((float(cells[1]), float(cells[3])))   # (force rate N/s, first slip mm)
    return rows


def test_the_slip_jumps_with_the_force_rate_at_breakaway():
    rows = _slip_rows()
    assert len(rows) == 5, rows
    rates = [r for r, _ in rows]
    assert rates == sorted(rates) and rates[0] < 30.0 and rates[-1] > 500.0, rows
    slow = [s for r, s in rows if r < 30.0]
    fast = [s for r, s in rows if r > 250.0]
    assert slow and max(slow) < 0.05, rows          # measured 0.005 mm at 9 N/s
    assert fast and min(fast) > 0.5, rows            # measured 0.86 mm at 308 N/s, 1.11 at 927
    # and no more than a few times the spring-mass estimate 2 * 30 N / 6.4e4 N/m = 0.93 mm
    assert max(fast) < 3.0, rows

"""research/cascade_family.py on one bench (the real script in a subprocess): epneu-calibrate
runs on that bench's twin and its values, not the bench's true ones, reach the runs."""
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "research"))


def test_one_bench_is_calibrated_and_run_with_its_calibration(tmp_path):
    import cascade_family

    (i, bench), = cascade_family.benches(1)[0]
    out = tmp_path / "fam.json"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "research", "cascade_family.py"), "--config",
                        "configs/twin.yaml", "--config", "configs/twin-tuned.yaml", "--config", "configs/twin-cascade.yaml",
                        "--set", "controller.model.mass=3.4", "--n", "1", "--json", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(out.read_text())
    F_c, F_s = d["calibration"]["0"]
    # measured on the bench's twin: near its true friction, not equal to it (nor the twin's 60/90 N)
    assert abs(F_c - bench["plant.coulomb_friction"]) < 3.0 and F_c != bench["plant.coulomb_friction"]
    assert (F_c, F_s) != (59.53, 89.67)
    assert sorted(row[1] for row in d["rows"]) == ["constant", "sine"]
    assert all(row[2] == 0 for row in d["rows"]), d["rows"]       # no fault
    assert "pass" in r.stdout

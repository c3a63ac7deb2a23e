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
    assert set(d["benches"]["0"]) == set(bench) and d["calibration_error"] == {}


def test_family_failures_reads_the_json_and_finds_what_the_failures_follow(tmp_path):
    """research/family_failures.py on a JSON of cascade_family's shape (the spec's first 8 benches,
    sup made to grow with the Stribeck peak, the sine failing above 30 N, one bench inconclusive):
    the counts, rho = +1 for the peak, the inconclusive bench told apart."""
    import cascade_family

    bl, _ = cascade_family.benches(8)
    rows, benches, cal = [], {}, {}
    for i, b in bl:
        b = {k: (v.item() if hasattr(v, "item") else v) for k, v in b.items()}
        benches[str(i)] = b
        peak = max(b["plant.static_friction"], b["plant.coulomb_friction"]) - b["plant.coulomb_friction"]
        rows.append([i, "sine", 0, 2e-4 + 1e-5 * peak if peak <= 30.0 else 6e-4 + 1e-5 * peak, False])
        rows.append([i, "constant", 0, 1e-4 + 1e-6 * peak, False])
        cal[str(i)] = None if i == 3 else [b["plant.coulomb_friction"] + 35.0, max(b["plant.static_friction"], b["plant.coulomb_friction"]) + 15.0]
    f = tmp_path / "fam.json"
    f.write_text(json.dumps({"rows": rows, "calibration": cal, "calibration_error": {"3": "inconclusive: x"},
                             "benches": benches}))
    r = subprocess.run([sys.executable, os.path.join(ROOT, "research", "family_failures.py"), str(f)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    n_fail = sum(1 for row in rows if row[3] > 5e-4)
    assert 0 < n_fail < 8                # the 8 first benches: some peaks above 30 N, some below
    assert f"{16 - n_fail}/16 pass" in r.stdout
    peak_line = next(line for line in r.stdout.splitlines() if line.startswith("peak F_s-F_c N"))
    assert "rho all +1.00" not in peak_line and "sine +1.00" in peak_line and "constant +1.00" in peak_line
    assert "inconclusive" in r.stdout and "cal F_c - true N" in r.stdout

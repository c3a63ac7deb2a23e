"""epneu-sweep: spec validation (exit 2, one line naming the key), grid and draw expansion,
rows equal to `epneu-run --fast --summary` bit for bit, failed and refused runs as rows,
--resume, the Parquet/CSV table read back."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from epneu_rt import sweep
from epneu_rt.sweep import results
from epneu_rt.sweep import spec as spec_mod

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SIM = ROOT / "configs" / "ideal.yaml"

COLLECT = ["tracking.max_abs_sigma_after_tf", "tracking.sigma_at_tf", "tracking.sigma_at_half_tf",
           "tracking.rms_sigma_after_tf", "control.max_abs_u", "control.total_variation_u", "design.tf",
           "design.delta0", "timing.cycles", "stop_reason"]


def write_spec(tmp_path: Path, body: str, name="spec.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body).replace("@SIM@", str(SIM)))
    return p


def run_main(argv, capsys):
    code = sweep.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# --- validation -------------------------------------------------------------------------------
GOOD = """
base: @SIM@
overrides: {loop.duration: 1.0}
grid:
  controller.tf: [2.0, 3.0]
collect: [tracking.max_abs_sigma_after_tf]
bounds: ["tracking.max_abs_sigma_after_tf <= 5e-4"]
"""

BAD = [
    # (what to change, the key the one line must name, a word of the problem)
    ("grid:\n  controller.tf: 2.0\n", "grid.controller.tf", "expected a list"),
    ("grid:\n  controller.tff: [2.0, 3.0]\n", "grid.controller.tff", "unknown key"),
    ("grid:\n  controller.tf: [2.0, -1.0]\n", "grid.controller.tf[1]", "must be > 0"),
    ("grid:\n  controller.tf: []\n", "grid.controller.tf", "non-empty"),
    ("draws: {n: 3, keys: {controller.tf: {dist: gauss, mean: 2}}}\n", "draws.keys.controller.tf",
     "unknown distribution 'gauss'"),
    ("draws: {n: 3, keys: {controller.tf: {dist: uniform, low: 5, high: 2}}}\n", "draws.keys.controller.tf",
     "must be above low"),
    ("draws: {n: 3, keys: {plant.mass: {dist: normal, mean: 3.4}}}\n", "draws.keys.plant.mass.std", "missing"),
    ("draws: {n: 0, keys: {plant.mass: {dist: normal, mean: 3.4, std: 0.1}}}\n", "draws.n", "greater than"),
    ("draws: {n: 3, keys: {plant.mass: {dist: log-uniform, low: 0, high: 1}}}\n", "draws.keys.plant.mass.low",
     "greater than 0"),
    ("bounds: ['tracking.max_abs_sigma_after_tf <== 5e-4']\n", "bounds[0]", "cannot read"),
    ("bounds: ['tracking.max_abs_sigma_after_tf <= five']\n", "bounds[0]", "cannot read"),
    ("bounds: ['control.max_abs_u <= 10', 'controller.tf <= 3']\n", "bounds[1]", "not a key of the run summary"),
    ("collect: [trackin.sup]\n", "collect[0]", "not a key of the run summary"),
    ("collect: []\n", "collect", "at least one"),
    ("gird: {controller.tf: [1]}\n", "gird", "unknown key"),
    ("overrides: {loop.mode: realtime}\n", "overrides.loop.mode", "set by epneu-sweep"),
    ("overrides: {loop.duration: 0}\n", "overrides.loop.duration", "above 0"),
    ("report: {metric: control.max_abs_u}\n", "report.metric", "not collected"),
    ("report: {heatmap: [controller.tf, reference]}\n", "report.heatmap[1]", "not a grid key"),
    ("keep_mcap: maybe\n", "keep_mcap", "boolean"),
    ("base: /nonexistent/x.yaml\n", "base", "cannot read"),
]


def _variant(change: str) -> str:
    """GOOD with the top-level keys of ``change`` replaced."""
    import yaml
    base = yaml.safe_load(GOOD.replace("@SIM@", str(SIM)))
    base.update(yaml.safe_load(change))
    return yaml.safe_dump(base, sort_keys=False)


@pytest.mark.parametrize("change,key,word", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_an_invalid_spec_is_one_line_naming_the_key(tmp_path, capsys, change, key, word):
    p = tmp_path / "bad.yaml"
    p.write_text(_variant(change))
    code, out, err = run_main([p, "--out", tmp_path / "out"], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"epneu-sweep: {key}: "), lines[0]
    assert word in lines[0], lines[0]
    assert not (tmp_path / "out" / results.TABLE).exists()


def test_the_console_script_refuses_a_bad_spec_with_exit_2(tmp_path):
    p = write_spec(tmp_path, GOOD.replace("controller.tf: [2.0, 3.0]", "controller.tf: 2.0"))
    r = subprocess.run([str(BIN / "epneu-sweep"), str(p)], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        "epneu-sweep: grid.controller.tf: expected a list of values (or a mapping of labels to values), got 2.0"]
    assert r.stdout == ""


def test_options_are_checked(tmp_path, capsys):
    p = write_spec(tmp_path, GOOD)
    code, _, err = run_main([p, "--workers", "0"], capsys)
    assert code == 2 and err.strip() == "epneu-sweep: --workers: must be at least 1, got 0"
    code, _, err = run_main([p, "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], capsys)
    assert code == 2 and err.startswith("epneu-sweep: --workers:")
    f = tmp_path / "afile"
    f.write_text("")
    code, _, err = run_main([p, "--out", f], capsys)
    assert code == 2 and "--out" in err


# --- expansion --------------------------------------------------------------------------------
def test_grid_is_the_cartesian_product_in_order(tmp_path):
    p = write_spec(tmp_path, """
        base: @SIM@
        grid:
          controller.tf: [2, 3, 4]
          reference: {sine: {kind: sine, amplitude: 0.04, omega: 1.0}, constant: {kind: constant, value: 0.04}}
        collect: [tracking.sigma_at_tf]
    """)
    ls = spec_mod.load(str(p))
    runs = spec_mod.expand(ls)
    assert len(runs) == 6
    assert [(r.labels["controller.tf"], r.labels["reference"]) for r in runs] == [
        (2, "sine"), (2, "constant"), (3, "sine"), (3, "constant"), (4, "sine"), (4, "constant")]
    assert runs[1].params["reference"] == {"kind": "constant", "value": 0.04}
    assert runs[1].sets == ["controller.tf=2", 'reference={"kind": "constant", "value": 0.04}']
    assert len({r.run_id for r in runs}) == 6
    assert [r.run_id for r in spec_mod.expand(spec_mod.load(str(p)))] == [r.run_id for r in runs]  # stable


def test_draws_follow_their_distributions_reproducibly(tmp_path):
    body = """
        base: @SIM@
        grid: {reference: [{kind: constant, value: 0.04}, {kind: constant, value: 0.02}]}
        draws:
          n: 400
          seed: 7
          keys:
            controller.tf: {dist: uniform, low: 2, high: 5}
            plant.mass: {dist: normal, mean: 3.4, std: 0.17}
            controller.differentiator.L: {dist: log-uniform, low: 3, high: 30}
            controller.estimator: {dist: choice, values: [auto, kalman]}
            sensors.seed: {dist: integers, low: 0, high: 9}
        collect: [tracking.sigma_at_tf]
    """
    runs = spec_mod.expand(spec_mod.load(str(write_spec(tmp_path, body))))
    assert len(runs) == 800
    first = runs[:400]
    assert [r.params["plant.mass"] for r in first] == [r.params["plant.mass"] for r in runs[400:]]  # same draws
    tf = [r.params["controller.tf"] for r in first]
    mass = [r.params["plant.mass"] for r in first]
    L = [r.params["controller.differentiator.L"] for r in first]
    assert 2 <= min(tf) and max(tf) <= 5 and abs(sum(tf) / 400 - 3.5) < 0.15
    mean = sum(mass) / 400
    std = (sum((m - mean) ** 2 for m in mass) / 399) ** 0.5
    assert abs(mean - 3.4) < 0.03 and abs(std - 0.17) < 0.025
    assert 3 <= min(L) and max(L) <= 30
    import math
    assert abs(sum(math.log(x) for x in L) / 400 - 0.5 * (math.log(3) + math.log(30))) < 0.12
    assert {r.params["controller.estimator"] for r in first} == {"auto", "kalman"}
    seeds = {r.params["sensors.seed"] for r in first}
    assert seeds == set(range(10)) and all(isinstance(s, int) for s in seeds)
    assert [r.draw for r in first] == list(range(400))
    assert len({r.run_id for r in runs}) == 800
    # the same seed draws the same values; another key leaves the others' draws alone
    again = spec_mod.expand(spec_mod.load(str(write_spec(tmp_path, body.replace(
        "            sensors.seed: {dist: integers, low: 0, high: 9}\n", ""), "b.yaml"))))
    assert [r.params["plant.mass"] for r in again] == [r.params["plant.mass"] for r in runs]
    other = spec_mod.expand(spec_mod.load(str(write_spec(tmp_path, body.replace("seed: 7", "seed: 8"), "c.yaml"))))
    assert [r.params["plant.mass"] for r in other] != [r.params["plant.mass"] for r in runs]


def test_bounds_parse_and_hold():
    b = spec_mod.parse_bound("tracking.max_abs_sigma_after_tf <= 5e-4")
    assert (b.key, b.op, b.value) == ("tracking.max_abs_sigma_after_tf", "<=", 5e-4)
    assert b.holds(5e-4) and not b.holds(5.0001e-4) and not b.holds(None) and not b.holds(float("nan"))
    r = spec_mod.parse_bound("2e-3 <= tracking.sigma_at_half_tf < 1")
    assert r.holds(0.5) and not r.holds(1e-3) and not r.holds(1.0)
    with pytest.raises(ValueError):
        spec_mod.parse_bound("1 >= tracking.x <= 2")


# --- real runs --------------------------------------------------------------------------------
ROWS_SPEC = """
name: rows
base: @SIM@
overrides: {loop.duration: 1.5, controller.tf: 1.0}
grid:
  reference:
    ok: {kind: sine, amplitude: 0.04, omega: 1.0}
    too_far: {kind: constant, value: 0.09}                # beyond the stroke: arming refused
  sim.faults:
    none: []
    nan: [{kind: nan, start: 0.5, duration: 0.1}]          # a latched fault: exit 3
collect: %s
bounds: ["tracking.max_abs_sigma_after_tf <= 5e-4"]
""" % json.dumps(COLLECT)


def epneu_run_summary(tmp_path: Path, sets: list[str], name: str) -> tuple[int, dict | None]:
    """The real console script: epneu-run --fast --summary, with the run's --set."""
    out = tmp_path / f"{name}.json"
    args = [str(BIN / "epneu-run"), "--config", str(SIM), "--fast", "--no-record", "--quiet",
            "--summary", str(out)]
    for s in sets:
        args += ["--set", s]
    r = subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    return r.returncode, (json.loads(out.read_text()) if out.exists() else None), r.stderr


@pytest.fixture(scope="module")
def rows_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rows")
    p = write_spec(tmp, ROWS_SPEC)
    out = tmp / "out"
    code = sweep.main([str(p), "--out", str(out), "--workers", "2"])
    return tmp, p, out, code


@pytest.mark.slow
def test_a_row_equals_epneu_run_bit_for_bit_and_failures_are_rows(rows_sweep):
    tmp, p, out, code = rows_sweep
    assert code == 0
    table = pq.read_table(out / results.TABLE)
    rows = table.to_pylist()
    assert len(rows) == 4
    runs = spec_mod.expand(spec_mod.load(str(p)))
    by = {(r["reference"], r["sim.faults"]): r for r in rows}
    assert set(by) == {("ok", "none"), ("ok", "nan"), ("too_far", "none"), ("too_far", "nan")}
    assert [r["run_id"] for r in rows] == [r.run_id for r in runs]
    for run, row in zip(runs, rows):
        code_cli, summary, stderr = epneu_run_summary(tmp, run.sets, run.run_id)
        assert row["exit_code"] == code_cli, (row, stderr)
        if summary is None:
            assert row["summary_json"] is None
        for k in COLLECT:
            want = results._cell(results.lookup(summary, k))
            assert row[k] == want, (k, row[k], want)                    # bit for bit (floats: ==)
            assert type(row[k]) is type(want), k
        if summary is not None:  # the whole summary but the wall clock's figures
            got = json.loads(row["summary_json"])
            for section in ("design", "arming", "tracking", "control", "faults", "stop_reason"):
                assert got[section] == summary[section], section
    ok, fault = by[("ok", "none")], by[("ok", "nan")]
    assert ok["exit_code"] == 0 and ok["error"] is None and ok["status"] == "done"
    assert ok["pass"] is True and ok["timing.cycles"] == 1500
    assert fault["exit_code"] == 3 and fault["pass"] is False and "fault" in fault["error"]
    for key in (("too_far", "none"), ("too_far", "nan")):
        refused = by[key]
        assert refused["exit_code"] == 2 and refused["pass"] is False
        assert refused["error"].startswith("refusing to arm"), refused["error"]
        assert refused["tracking.max_abs_sigma_after_tf"] is None
    # the CSV holds the same rows, floats to the last bit
    with open(out / results.CSV, newline="") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert [r["run_id"] for r in csv_rows] == [r["run_id"] for r in rows]
    assert float(csv_rows[0]["tracking.max_abs_sigma_after_tf"]) == rows[0]["tracking.max_abs_sigma_after_tf"]
    assert "summary_json" not in csv_rows[0]
    # the printed summary and the markdown table
    text = (out / results.SUMMARY).read_text()
    assert "pass: 1/4 (25.0 %)" in text and "exit codes: 0 x1, 2 x2, 3 x1" in text
    md = (out / results.MARKDOWN).read_text()
    assert md.count("\n") == 6 and "refusing to arm" in md
    assert (out / "heatmap_tracking.max_abs_sigma_after_tf.png").stat().st_size > 5000


@pytest.mark.slow
def test_resume_runs_only_the_rows_not_done(rows_sweep, tmp_path, capsys):
    _, p, out0, _ = rows_sweep
    import shutil
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    before = {r["run_id"]: r for r in pq.read_table(out / results.TABLE).to_pylist()}
    # one more grid value, and one completed row lost by the engine: 2 rows to run
    text = p.read_text().replace("    nan: [{kind: nan",
                                 "    stuck: [{kind: stuck, start: 0.5, duration: 0.2}]\n    nan: [{kind: nan")
    p2 = tmp_path / "more.yaml"
    p2.write_text(text)
    t = pq.read_table(out / results.TABLE).to_pylist()
    lost_id = next(r["run_id"] for r in t if r["reference"] == "ok" and r["sim.faults"] == "none")
    for r in t:
        if r["run_id"] == lost_id:
            r.update(status="lost", exit_code=None, summary_json=None)
    ls = spec_mod.load(str(p))
    results.write(ls, [{**r} for r in t], str(out))
    code, stdout, _ = run_main([p2, "--out", out, "--workers", "1", "--resume"], capsys)
    assert code == 0
    assert "6 runs (3 run now, 3 from an earlier sweep)" in stdout
    after = pq.read_table(out / results.TABLE).to_pylist()
    assert len(after) == 6
    for r in after:
        if r["run_id"] in before and r["run_id"] != lost_id:
            old = before[r["run_id"]]
            assert (r["worker"], r["wall_s"], r["summary_json"]) == (old["worker"], old["wall_s"], old["summary_json"])
    redone = next(r for r in after if r["run_id"] == lost_id)
    assert redone["status"] == "done" and redone["exit_code"] == 0
    assert redone["tracking.max_abs_sigma_after_tf"] == before[lost_id]["tracking.max_abs_sigma_after_tf"]
    # all done: a second --resume runs nothing and starts no cluster
    code, stdout, _ = run_main([p2, "--out", out, "--resume", "--no-figures"], capsys)
    assert code == 0 and "(0 run now, 6 from an earlier sweep) on no engine" in stdout


@pytest.mark.slow
def test_keep_mcap_and_monte_carlo_figure(tmp_path, capsys):
    p = write_spec(tmp_path, """
        name: mc
        base: @SIM@
        overrides: {loop.duration: 0.5}
        draws:
          n: 3
          seed: 3
          keys: {plant.mass: {dist: normal, mean: 3.4, std: 0.17}, sensors.seed: {dist: integers, low: 0, high: 99}}
        collect: [control.max_abs_u, record.messages]
        bounds: ["control.max_abs_u <= 10"]
        keep_mcap: true
    """)
    out = tmp_path / "out"
    code, stdout, _ = run_main([p, "--out", out, "--workers", "1"], capsys)
    assert code == 0, stdout
    rows = pq.read_table(out / results.TABLE).to_pylist()
    assert [r["exit_code"] for r in rows] == [0, 0, 0]
    for r in rows:
        assert (out / "mcap" / f"{r['run_id']}.mcap").stat().st_size > 1000
        assert r["record.messages"] == 501          # 500 cycles and the final safe write
    assert (out / "montecarlo.png").stat().st_size > 5000
    assert "pass: 3/3 (100.0 %)" in stdout
    # stdout is not a terminal here: no progress bar, the summary only
    assert stdout.startswith("epneu-sweep: mc: 3 runs") and "\r" not in stdout and "run/s" not in stdout


def test_cli_run_is_safe_to_call_repeatedly_in_one_process(tmp_path, monkeypatch):
    """The worker's code path, twice in this process: same numbers, nothing left installed."""
    import signal

    from epneu_rt.sweep.task import run_task

    monkeypatch.chdir(tmp_path)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    import gc
    task = {"run_id": "x", "base": str(SIM), "sets": ["loop.duration=0.5"], "mcap": None}
    a, b = run_task(task), run_task(task)
    assert a["exit_code"] == b["exit_code"] == 0
    assert a["summary"]["tracking"] == b["summary"]["tracking"]
    assert a["summary"]["control"] == b["summary"]["control"]
    assert {s: signal.getsignal(s) for s in handlers} == handlers
    assert gc.isenabled()
    assert not os.listdir(tmp_path)  # nothing written in the working directory by a task


@pytest.mark.slow
def test_an_interrupted_sweep_keeps_its_rows_and_resume_finishes_it(tmp_path):
    """SIGTERM in the middle: exit 130, the rows done are in the table; --resume runs the rest."""
    import signal
    import time

    p = write_spec(tmp_path, """
        name: stop
        base: @SIM@
        overrides: {loop.duration: 1.0, controller.tf: 0.75}
        draws: {n: 10, seed: 5, keys: {sensors.seed: {dist: integers, low: 0, high: 1000000}}}
        collect: [tracking.max_abs_sigma_after_tf]
        keep_mcap: true
    """)
    out = tmp_path / "out"
    proc = subprocess.Popen([str(BIN / "epneu-sweep"), str(p), "--out", str(out), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        # a run's MCAP appears when it starts: 3 files with 2 workers = at least one run done
        while len(list((out / "mcap").glob("*.mcap"))) < 3:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode == 0:   # the machine was quicker than the signal: nothing left to test
        pytest.skip("the sweep completed before SIGTERM arrived")
    assert proc.returncode == 130, stderr
    rows = pq.read_table(out / results.TABLE).to_pylist()
    done = len(rows)
    assert 1 <= done < 10
    assert f"epneu-sweep: interrupted: {done} of 10 rows written" in stderr
    assert all(r["status"] == "done" and r["exit_code"] == 0 for r in rows)
    r = subprocess.run([str(BIN / "epneu-sweep"), str(p), "--out", str(out), "--workers", "2", "--resume",
                        "--no-figures"], capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert f"10 runs ({10 - done} run now, {done} from an earlier sweep)" in r.stdout
    after = pq.read_table(out / results.TABLE).to_pylist()
    assert [x["draw"] for x in after] == list(range(10))
    assert {x["run_id"]: x["summary_json"] for x in rows}.items() <= {x["run_id"]: x["summary_json"] for x in after}.items()


# the paper's scenario on the idealised plant (the figures docs/sweeps.md quotes were measured there)
@pytest.mark.parametrize("name,runs,base", [("eight-cases", 24, "ideal"), ("mismatch", 64, "ideal"),
                                           ("monte-carlo", 200, "ideal"), ("output-feedback", 136, "ideal"),
                                           ("twin-robustness", 104, "ideal")])
def test_the_project_specs_are_valid(name, runs, base):
    """specs/: every key names a configuration key, every grid value builds (as epneu-run would)."""
    ls = spec_mod.load(str(ROOT / "specs" / f"{name}.yaml"))
    expanded = spec_mod.expand(ls)
    assert len(expanded) == runs and len({r.run_id for r in expanded}) == runs
    assert ls.base == str(ROOT / "configs" / f"{base}.yaml")

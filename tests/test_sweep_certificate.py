"""The certificate epneu-sweep prints for a spec with bounds (issue 26 item 2): the pass
fraction of a spec whose pass fraction is known beforehand, its Clopper-Pearson interval
checked against scipy's binomtest and the closed form at the ends, the worst runs' epneu-run
lines run for real (the same metric), the rank correlations and the figure."""
from __future__ import annotations

import json
import math
import re
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest, spearmanr

from epneu_rt import config as config_mod
from epneu_rt import sweep
from epneu_rt.sweep import certificate, results
from epneu_rt.sweep import spec as spec_mod

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SIM = ROOT / "configs" / "ideal.yaml"


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (0, 10), (3, 10), (7, 10), (10, 10), (49, 50), (50, 50),
                                 (987, 1000), (1000, 1000), (1, 10000)])
def test_the_interval_is_clopper_pearson(k, n):
    lo, hi = certificate.clopper_pearson(k, n)
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)
    assert lo <= k / n <= hi
    if k == n:   # the closed form at the end: P(all n pass | p = low) = alpha / 2
        assert lo == pytest.approx(0.025 ** (1.0 / n), rel=1e-12) and hi == 1.0
    if k == 0:
        assert lo == 0.0 and hi == pytest.approx(1.0 - 0.025 ** (1.0 / n), rel=1e-12)


def test_the_interval_refuses_nonsense():
    for k, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError):
            certificate.clopper_pearson(k, n)


# constant references drawn across the stroke: a run passes exactly when the reference is within
# safety.stroke_limit - stroke_margin (arming refuses the others, exit 2), so the pass fraction is
# known from the draws before anything runs
KNOWN = """
name: known
base: @SIM@
overrides: {loop.duration: 1.5, controller.tf: 1.0, reference: {kind: constant, value: 0.04}}
draws:
  n: 12
  seed: 11
  keys:
    reference.value: {dist: uniform, low: 0.02, high: 0.11}
    plant.mass: {dist: uniform, low: 3.3, high: 3.5}
collect: [tracking.max_abs_sigma_after_tf, control.max_abs_u]
bounds: ["control.max_abs_u <= 10"]
report: {metric: control.max_abs_u, rows: 4}
"""


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("known")
    p = tmp / "known.yaml"
    p.write_text(textwrap.dedent(KNOWN).replace("@SIM@", str(SIM)))
    out = tmp / "out"
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = sweep.main([str(p), "--out", str(out), "--workers", "2"])
    return tmp, p, out, code, buf.getvalue()


def test_a_spec_with_a_known_pass_fraction_gives_it_with_its_interval(known):
    tmp, p, out, code, stdout = known
    assert code == 0, stdout
    ls = spec_mod.load(str(p))
    cfg = config_mod.load(str(SIM))
    y_lim = cfg["safety"]["stroke_limit"] - cfg["safety"]["stroke_margin"]
    values = [r.params["reference.value"] for r in spec_mod.expand(ls)]
    want = sum(1 for v in values if v <= y_lim)
    assert 0 < want < len(values)          # the draws straddle the stroke: both kinds are there
    rows = pq.read_table(out / results.TABLE).to_pylist()
    assert sum(r["pass"] for r in rows) == want
    for r in rows:                         # and for the reason the spec says
        assert r["pass"] == (r["reference.value"] <= y_lim), r
        if not r["pass"]:
            assert r["exit_code"] == 2 and r["error"].startswith("refusing to arm")
    ci = binomtest(want, len(values)).proportion_ci(confidence_level=0.95, method="exact")
    line = next(x for x in stdout.splitlines() if x.startswith("  certificate:"))
    assert line.startswith(f"  certificate: {want}/{len(values)} runs pass ({100 * want / len(values):.1f} %), "
                           f"95 % interval [{100 * ci.low:.2f} %, {100 * ci.high:.2f} %] (Clopper-Pearson); "
                           "pass = exit 0 and control.max_abs_u <= 10"), line
    assert line in (out / results.SUMMARY).read_text()


def test_the_worst_runs_come_with_the_epneu_run_line_that_reproduces_them(known):
    tmp, p, out, code, stdout = known
    lines = stdout.splitlines()
    i = next(j for j, x in enumerate(lines) if x.startswith("  worst 4 (no value first"))
    listed = lines[i + 1:i + 9]
    ids = [x.split()[0] for x in listed[0::2]]
    cmds = [x.strip() for x in listed[1::2]]
    assert all(c.startswith("epneu-run ") for c in cmds)
    rows = {r["run_id"]: r for r in pq.read_table(out / results.TABLE).to_pylist()}
    # the refused runs (no value) come first, then the largest max |u|
    refused = [r for r in rows.values() if r["exit_code"] == 2]
    assert set(ids[:len(refused)]) == {r["run_id"] for r in refused[:4]}
    checked = 0
    for run_id, cmd in zip(ids, cmds):
        args = shlex.split(cmd)
        summary = tmp / f"{run_id}.json"
        r = subprocess.run([str(BIN / "epneu-run"), *args[1:], "--quiet", "--summary", str(summary)],
                           capture_output=True, text=True, timeout=120, cwd=Path.cwd())
        row = rows[run_id]
        assert r.returncode == row["exit_code"], r.stderr
        if row["exit_code"] == 0:
            got = json.loads(summary.read_text())
            assert got["control"]["max_abs_u"] == row["control.max_abs_u"]     # the same run, bit for bit
            assert got["tracking"]["max_abs_sigma_after_tf"] == row["tracking.max_abs_sigma_after_tf"]
            checked += 1
        else:
            assert r.stderr.strip().splitlines()[-1].endswith(row["error"]), (r.stderr, row["error"])
    assert checked >= 1


def test_the_rank_correlations_and_the_figure(known):
    tmp, p, out, code, stdout = known
    ls = spec_mod.load(str(p))
    rows = pq.read_table(out / results.TABLE).to_pylist()
    ranks = certificate.rank_correlations(ls, rows, "control.max_abs_u")
    assert [k for k, _, _ in ranks] and {k for k, _, _ in ranks} <= {"reference.value", "plant.mass"}
    for key, rho, n in ranks:              # against scipy on the same pairs, by hand
        pairs = [(r[key], r["control.max_abs_u"]) for r in rows if r["control.max_abs_u"] is not None]
        assert n == len(pairs)
        assert rho == pytest.approx(spearmanr(*zip(*pairs)).statistic, abs=1e-12)
    line = next(x for x in stdout.splitlines() if x.startswith("  what goes with control.max_abs_u"))
    assert re.search(r"reference\.value [+-]\d\.\d\d", line), line
    assert (out / "certificate.png").stat().st_size > 5000
    assert math.isfinite(ranks[0][1])


def test_draws_sets_the_number_of_benches(tmp_path, capsys):
    p = tmp_path / "known.yaml"
    p.write_text(textwrap.dedent(KNOWN).replace("@SIM@", str(SIM)))
    ls = sweep.with_draws(spec_mod.load(str(p)), 40)
    runs = spec_mod.expand(ls)
    assert len(runs) == 40 and ls.spec.draws.n == 40 and ls.spec.draws.seed == 11
    for argv, line in ((["--draws", "0"], "epneu-sweep: --draws: must be at least 1, got 0"),
                       (["--draws", "20000"], "epneu-sweep: --draws: 20000: 20000 draws = 20000 runs, above max_runs")):
        assert sweep.main([str(p), "--out", str(tmp_path / "o"), *argv]) == 2
        assert capsys.readouterr().err.startswith(line)
    eight = ROOT / "specs" / "eight-cases.yaml"
    assert sweep.main([str(eight), "--out", str(tmp_path / "o"), "--draws", "3"]) == 2
    assert capsys.readouterr().err.strip() == "epneu-sweep: --draws: the spec has no draws to count"

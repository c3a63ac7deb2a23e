"""research/twin-search (research/notes/twin-attempts.md, "Fourth attempt"): its sampling, its candidates as
--set lines the real configuration validator accepts with the intended values, its objective
(a fault is +inf), its compass moves, and one real evaluation of the tuned setting through
twin-probe's run_case (the figures of research/notes/twin-attempts.md, "Tuned")."""
import importlib.machinery
import importlib.util
import math
import os

import numpy as np
import yaml

# research/ is not a package and has no conftest.py here (tests/ imports its own `conftest` by
# name): the paths from this file
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESEARCH = os.path.join(ROOT, "research")


def _search():
    path = os.path.join(RESEARCH, "twin-search")
    loader = importlib.machinery.SourceFileLoader("twin_search", path)
    spec = importlib.util.spec_from_loader("twin_search", loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def test_latin_hypercube_has_one_sample_per_stratum_and_stays_in_range():
    ts = _search()
    n = 40
    pts = ts.latin_hypercube(n, np.random.default_rng(3))
    assert len(pts) == n
    for name, kind, lo, hi in ts.SPACE:
        vals = [p[name] for p in pts]
        if kind == "cat":
            counts = [vals.count(v) for v in lo]
            assert max(counts) - min(counts) <= 1, (name, counts)
        else:
            bins = sorted(int((v - lo) / (hi - lo) * n) for v in vals)
            assert bins == list(range(n)), name


def test_candidates_are_valid_configurations_with_the_intended_values():
    from epneu_rt import config

    ts = _search()
    base = config.as_dict(config.load_file(os.path.join(ROOT, "configs", "twin.yaml")))
    for p in [ts.TUNED_POINT] + ts.latin_hypercube(5, np.random.default_rng(0)):
        ctl = dict(base["controller"])
        for s in ts.sets(p):
            k, v = s.split("=", 1)
            val = yaml.safe_load(v)
            ctl[k] = dict(ctl.get(k, {}), **val) if isinstance(val, dict) else val
        c = config.build(dict(base, controller=ctl), ["record.enabled=false"], os.path.join(ROOT, "configs"))
        cc = c["controller"]
        # numbers read back as floats (YAML 1.1 reads 1e-07 as a string), to 6 digits
        assert math.isclose(cc["observer"]["k1"], 10 ** p["k1"], rel_tol=1e-5)
        assert math.isclose(cc["kalman"]["r_position"], 10 ** p["r_position"], rel_tol=1e-5)
        assert math.isclose(cc["tracking_q"][2], 10 ** p["tq3"], rel_tol=1e-5)
        assert math.isclose(cc["compensation"]["coulomb_friction"], p["coulomb_friction"], rel_tol=1e-5, abs_tol=1e-9)
        assert cc["estimator"] == p["estimator"] and cc["compensation"]["friction_velocity"] == p["friction_velocity"]


def test_objective_is_the_worst_case_and_a_fault_is_infinite():
    ts = _search()
    ok = [{"sup": 1e-3, "fault": ""}, {"sup": 2e-3, "fault": ""}]
    assert ts.objective(ok) == 2e-3
    assert ts.objective(ok + [{"sup": 1e-4, "fault": "tracking_divergence"}]) == math.inf
    assert ts.objective(ok + [{"error": "ConfigError: x"}]) == math.inf
    assert ts.objective([]) == math.inf


def test_compass_moves_are_clipped_and_cover_the_categorical_values():
    ts = _search()
    p = dict(ts.TUNED_POINT, k1=3.0)      # at the top of its range (Kalman: L not moved)
    steps = {n: 0.5 for n, kind, *_ in ts.SPACE if kind != "cat"}
    moves = ts.neighbours(p, steps)
    k1 = sorted(m["k1"] for m in moves if m["k1"] != p["k1"])
    assert k1 == [2.5]                       # +step clipped away (no duplicate of p)
    assert {m["friction_velocity"] for m in moves} == {"nominal", "reference", "estimated"}
    assert all(m["L"] == p["L"] for m in moves)
    for m in moves:
        assert sum(m[k] != p[k] for k in ts.KEYS) == 1


def test_the_tuned_setting_evaluates_to_the_documented_worst():
    ts = _search()
    ev = ts.Evaluator(0)
    (r,) = ev.batch([ts.TUNED_POINT])
    ev.close()
    assert r["faults"] == 0
    assert abs(r["obj"] * 1e3 - 1.613) < 0.002 and abs(r["s_tf"] * 1e3 - 1.255) < 0.002, r


def test_fix_pins_keys_in_natural_units_and_the_compass_never_moves_them():
    ts = _search()
    fixed = ts.parse_fix(["controller.q=[1,1,1]", "friction_velocity=reference", "k1=200"])
    assert fixed["q1"] == fixed["q2"] == fixed["q3"] == 0.0       # log10(1): the paper's Q = I
    assert fixed["friction_velocity"] == "reference" and math.isclose(fixed["k1"], math.log10(200.0))
    p = dict(dict(ts.TUNED_POINT, q1=1.2), **fixed)
    assert "q=[1.000000e+00, 1.000000e+00, 1.000000e+00]" in ts.sets(p)
    steps = {n: 0.1 for n, kind, *_ in ts.SPACE if kind != "cat"}
    moves = ts.neighbours(p, steps, fixed=set(fixed))
    assert moves and all(m[k] == p[k] for m in moves for k in fixed)
    assert len(moves) < len(ts.neighbours(p, steps))
    for bad in (["nope=1"], ["q=[1,1]"]):
        try:
            ts.parse_fix(bad)
        except ValueError:
            pass
        else:
            raise AssertionError(bad)


def test_max_tv_is_a_soft_cap_on_the_score_not_on_the_objective():
    ts = _search()
    rows = [{"ref": "sine", "tf": 2.0, "s_tf": 1e-4, "sup": 4e-4, "tv": 3500.0, "umax": 5.0, "fault": ""}]
    s = ts.summarise(ts.TUNED_POINT, rows)
    assert ts.score(s) == s["obj"] == 4e-4                         # no cap: the score is the objective
    capped = dict(s, score=s["obj"] + ts.TV_WEIGHT * (3500.0 - 3000.0))
    assert math.isclose(ts.score(capped), 4.5e-4)                 # 500 V over: +0.05 mm
    assert ts.best([capped, dict(s, obj=4.2e-4, score=4.2e-4, cases=[["x", 1, 0, 0, 0]])], 1)[0]["obj"] == 4.2e-4


def test_stall_variant_measures_the_recovery_from_a_second_after_the_stall():
    """`--stall 3.0,0.1` (twin-probe): the loop skips 100 cycles at 3 s with the command held;
    "sup" is the worst error from 4.1 s on, the recovery the issue asks for (item 4). The same
    case without the stall measures from tF, with it the stall's excursion (several mm)
    is left out by design, but a run that does not recover shows."""
    ts = _search()
    pr = ts.probe()
    o = pr.parser().parse_args(["--safety", "--exit-on-fault", "--stall", "3.0,0.1"])
    row = pr.run_case(("sine", 2.0, o))
    assert not row["fault"], row
    # the tuned setting, stalled: back to its own level of tracking (its worst after tF
    # without a stall is 1.6 mm) one second after the stall
    assert 0.0 < row["sup"] < 2.5e-3
    o2 = pr.parser().parse_args(["--safety", "--exit-on-fault", "--stall", "3.0,0.1", "--set",
                                 "tracking_q=[1.0e+05, 1.0e+07, 10.0]"])
    slow = pr.run_case(("sine", 2.0, o2))      # a slow position pole: still off a second later
    o3 = pr.parser().parse_args(["--safety", "--exit-on-fault", "--set", "tracking_q=[1.0e+05, 1.0e+07, 10.0]"])
    unstalled = pr.run_case(("sine", 2.0, o3))
    # measured: 2.68 mm stalled against 0.69 mm without the stall (and 1.43 mm for the tuned one)
    assert not slow["fault"] and slow["sup"] > 2.0 * unstalled["sup"] and slow["sup"] > row["sup"]

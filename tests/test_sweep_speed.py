"""A sweep's run costs its loop (issue 26 item 1), and stays the run epneu-run makes:

* the arming prediction through the loop's row sink equals the one through simulate(), bit for bit;
* its compiled nominal cycle (epneu_rt.nominal): the sim cycle written out equals the HAL's calls;
* its cache key: every input the nominal run reads misses the cache when changed, equal inputs
  hit it, and every input left out of the key is shown not to change the prediction;
* the reference scan read off running maxima equals the scan;
* the worker's typed configuration equals config.load(base, --set ...) for the project's specs;
* a value's JSON read back as epneu-run reads --set K=JSON (YAML) is the typed value.
No timing here: the speed figures are scripts/bench-sweep's."""
from __future__ import annotations

import json
import math
import random
from pathlib import Path

import numpy as np
import pytest

from epneu_rt import arming
from epneu_rt import config as config_mod
from epneu_rt.session import Session
from epneu_rt.sweep import spec as spec_mod
from epneu_rt.sweep import task as task_mod
from epneu_rt.sweep import tasks_for

ROOT = Path(__file__).resolve().parents[1]
IDEAL = str(ROOT / "configs" / "ideal.yaml")
TWIN = str(ROOT / "configs" / "sim.yaml")
# setting G (ismc), the main job before issue 27 item 3: its valve offset is the handle for a NaN
G_TWIN = [str(ROOT / "configs" / "twin.yaml"), str(ROOT / "configs" / "twin-tuned.yaml")]
FAST = ["loop.mode=fast", "record.enabled=false"]


def armed(cfg):
    """(cfg, initial plant state) as Session.arm predicts from."""
    s = Session(cfg)
    s.build()
    try:
        d = s.runtime.arm()
        m0 = s.runtime.m0
        return arming.initial_plant(cfg, d["x0"], 0.5 * (m0.p_P + m0.p_N))
    finally:
        s.backend.close()


@pytest.mark.parametrize("base,sets", [
    (IDEAL, ["loop.duration=3.0"]),
    (IDEAL, ["loop.duration=3.0", "reference={kind: constant, value: 0.04}"]),
    (TWIN, ["loop.duration=4.0", "sensors.seed=7", "controller.tf=0.5"]),
    (IDEAL, ["loop.duration=2.0", "controller.tf=0.1", "limits.u_max=0.5"]),     # infeasible: the tF scan
])
def test_the_fast_prediction_is_simulates_bit_for_bit(base, sets):
    cfg = config_mod.load(base, FAST + sets)
    initial = armed(cfg)
    arming.clear_cache()
    want = arming.predict_by_simulate(cfg, initial)
    got = arming.predict(cfg, initial)
    assert got == want
    for tf in (0.3, 1.0, 3.0):
        assert arming.predict(cfg, initial, tf) == arming.predict_by_simulate(cfg, initial, tf)


def _spec_configs(name, pick):
    ls = spec_mod.load(str(ROOT / "specs" / f"{name}.yaml"))
    runs = spec_mod.expand(ls)
    for t in tasks_for(ls, [runs[i] for i in pick(len(runs))], "/tmp"):
        yield t["run_id"], task_mod.typed_config(t["base"], [*task_mod.forced_params(None), *t["params"]],
                                                 t["base_text"])


@pytest.mark.parametrize("name,pick", [
    ("eight-cases", lambda n: range(0, n, 3)),                          # the 8 cases of each controller
    ("bench-family", lambda n: [0, 1, 2, n // 2, n // 2 + 1, n - 1]),   # benches of both references
])
def test_the_plain_nominal_cycle_is_the_runtimes_bit_for_bit(name, pick):
    """The prediction's own cycle (no Runtime) against simulate()'s, on the 8 cases and family
    benches, each from its own first sample, with its own tF and a longer and a shorter one."""
    for run_id, cfg in _spec_configs(name, pick):
        initial = armed(cfg)
        arming.clear_cache()
        for tf in (None, 0.5, 7.5):
            assert arming.predict(cfg, initial, tf) == arming.predict_by_simulate(cfg, initial, tf), (run_id, tf)


class _SensorDiesAt:
    """A world (hal.sim's protocol) whose sensors fail from ``t_fail`` on: ``sample`` raises."""

    def __init__(self, world, t_fail):
        self.world, self.t_fail = world, t_fail
        self.sample_ahead = world.sample_ahead

    @property
    def t(self):
        return self.world.t

    def now(self):
        return self.world.now()

    def reset(self):
        self.world.reset()

    def advance(self, duration, u):
        self.world.advance(duration, u)

    def sample(self, seq):
        if self.world.t >= self.t_fail:
            raise OSError("sensor bus gone")
        return self.world.sample(seq)

    def stats(self):
        return self.world.stats()


def test_a_cycle_that_raises_runs_the_prediction_on_the_runtime(monkeypatch):
    """A nominal run whose bench read raises from 0.5 s on: the Runtime latches the fault
    (u = 0 from then on) and goes on; the plain cycle hands the whole run to it, so the rows
    are the Runtime's."""
    from hal.sim import SimBackend

    setup = arming._nominal_setup

    def failing_setup(c, duration, initial):
        c2, backend, ctl = setup(c, duration, initial)
        return c2, SimBackend(_SensorDiesAt(backend.world, 0.5), 1.0 / c2["loop"]["rate_hz"]), ctl

    monkeypatch.setattr(arming, "_nominal_setup", failing_setup)
    cfg = config_mod.load(IDEAL, FAST + ["loop.duration=1.0"])
    initial = armed(cfg)
    c = arming._prediction_cfg(cfg, cfg["controller"]["tf"])
    runtime_run, calls = arming._nominal_run_on_runtime, []

    def counted(*a):
        calls.append(a)
        return runtime_run(*a)
    monkeypatch.setattr(arming, "_nominal_run_on_runtime", counted)
    y, u, diverged = arming._nominal_run(c, 1.0, initial)
    assert len(calls) == 1                              # handed over to the Runtime
    want_y, want_u, want_div = runtime_run(c, 1.0, initial)
    assert (u == want_u).all() and diverged == want_div
    assert ((y == want_y) | (np.isnan(y) & np.isnan(want_y))).all()
    assert u[400] != 0.0 and (u[501:] == 0.0).all()     # the fault latched near 0.5 s: safe since


def _nominal_parts(cfg, tf=None):
    """(prediction configuration, horizon, initial state) of ``cfg``'s arming prediction."""
    tf = cfg["controller"]["tf"] if tf is None else tf
    return arming._prediction_cfg(cfg, tf), arming.horizon(cfg, tf), armed(cfg)


def _opened(c, duration, initial):
    """The nominal run's backend and controller, opened and armed as arming._nominal_run does."""
    _, backend, ctl = arming._nominal_setup(c, duration, initial)
    backend.open()
    backend.safe_state()
    ctl.arm(0.0, backend.read(0.0))
    return backend, ctl


def _cycles(run, backend, ctl, n):
    rows = np.empty(n), np.empty(n), np.empty(n)
    assert run(backend, ctl, n, 1e-3, *rows) == n
    return rows


@pytest.mark.parametrize("name,pick", [
    ("eight-cases", lambda n: range(1, n, 5)),
    ("bench-family", lambda n: [3, n - 2]),
])
def test_the_written_out_sim_cycle_is_the_hals_calls_bit_for_bit(name, pick):
    """epneu_rt.nominal: on the plain sim bench every nominal run has, the cycle written out
    (_run_plain) against the same cycles through the HAL's own read/write/after_cycle
    (_run_calls): the same rows and the same plant state and backend state after, bit for
    bit; and arming takes the written-out cycle there (so the bit-for-bit tests above cover it)."""
    from epneu_rt import nominal

    for run_id, cfg in _spec_configs(name, pick):
        c, duration, initial = _nominal_parts(cfg)
        n = int(round(duration * cfg["loop"]["rate_hz"]))
        b1, ctl1 = _opened(c, duration, initial)
        b2, ctl2 = _opened(c, duration, initial)
        world = nominal.plain_world(b1)
        assert world is not None, run_id
        got = _cycles(lambda b, *a: nominal._run_plain(b, world.plant, *a), b1, ctl1, n)
        want = _cycles(nominal._run_calls, b2, ctl2, n)
        for g, w in zip(got, want):
            assert (g == w).all(), run_id
        p1, p2 = b1.world.plant, b2.world.plant
        assert (p1.t, p1.y, p1.v, p1.p_P, p1.p_N) == (p2.t, p2.y, p2.v, p2.p_P, p2.p_N), run_id
        assert (b1._seq, b1._u, b1._next) == (b2._seq, b2._u, b2._next), run_id
        b1.close()
        b2.close()


def test_a_backend_that_is_not_the_plain_sim_takes_the_hals_calls():
    """A method replaced on the backend, a world that is not a SimWorld, sensors that are not
    ideal or whose load cell is noisy: no written-out cycle (nominal.plain_world is None)."""
    from hal.sim import SimBackend

    from epneu_rt import nominal

    cfg = config_mod.load(IDEAL, FAST + ["loop.duration=1.0"])
    c, duration, initial = _nominal_parts(cfg)
    backend, _ = _opened(c, duration, initial)
    assert nominal.plain_world(backend) is not None
    backend.after_cycle = backend.after_cycle
    assert nominal.plain_world(backend) is None
    backend, _ = _opened(c, duration, initial)
    assert nominal.plain_world(SimBackend(_SensorDiesAt(backend.world, 0.5), 1e-3)) is None
    backend.world.sensors.ideal = False
    assert nominal.plain_world(backend) is None
    backend, _ = _opened(c, duration, initial)
    backend.world.sensors.load_noise = 2.0      # a noisy load cell: the plain cycle reads it exactly
    assert nominal.plain_world(backend) is None


def test_a_non_finite_command_runs_the_prediction_on_the_runtime(monkeypatch):
    """A nominal run whose controller asks for a non-finite command from the first cycle: the
    written-out cycle stops (nominal.Irregular, as the HAL's write refuses it), the Runtime
    runs the prediction (its write refuses it too, the fault latched, u = 0) and its rows are
    the prediction's."""
    from epneu_rt import nominal

    setup = arming._nominal_setup

    def nan_offset(c, duration, initial):
        c2, backend, ctl = setup(c, duration, initial)
        ctl._comp_valve, ctl.valve_offset = True, math.nan    # u = opening - offset: NaN
        return c2, backend, ctl

    monkeypatch.setattr(arming, "_nominal_setup", nan_offset)
    cfg = config_mod.load(G_TWIN, FAST + ["loop.duration=1.0"])
    c, duration, initial = _nominal_parts(cfg)
    backend, ctl = arming._nominal_setup(c, duration, initial)[1:]
    backend.open()
    ctl.arm(0.0, backend.read(0.0))
    with pytest.raises(nominal.Irregular, match="non-finite command"):
        _cycles(nominal.run, backend, ctl, 10)
    runtime_run, calls = arming._nominal_run_on_runtime, []

    def counted(*a):
        calls.append(a)
        return runtime_run(*a)
    monkeypatch.setattr(arming, "_nominal_run_on_runtime", counted)
    y, u, diverged = arming._nominal_run(c, duration, initial)
    assert len(calls) == 1
    want_y, want_u, want_div = runtime_run(c, duration, initial)
    assert np.array_equal(u, want_u, equal_nan=True) and diverged == want_div
    assert np.array_equal(y, want_y, equal_nan=True)
    assert math.isnan(u[0]) and (u[1:] == 0.0).all()    # the first write refused: safe since


def _cfg(sets=()):
    # the bench family's: the controller keeps the nominal mass whatever the bench's
    return config_mod.load(TWIN, FAST + ["loop.duration=3.0", "reference={kind: constant, value: 0.03}",
                                         "controller.model.mass=3.4", *sets])


INITIAL = (0.0, 0.0, 5.01e5, 5.0e5)

# (what changes, --set items or a new initial state): each is read by the nominal run
READ = [
    ("tF", ["controller.tf=2.5"], None),
    ("reference", ["reference.value=0.031"], None),
    ("reference kind", ["reference={kind: sine, amplitude: 0.03, omega: 1.0}"], None),
    ("controller gains", ["controller.tracking_q=[1.0e+8, 1.0e+7, 1.0e+3]"], None),
    ("controller psi form", ["controller.psi_form=printed"], None),
    ("controller kind", ["controller.kind=ism_sign"], None),
    ("controller's model mass", ["controller.model.mass=3.5"], None),
    ("controller's model polynomials", ["controller.model.psi_plus=[0, 0, 0, 0, 0, 0.0019]"], None),
    ("plant the model takes (area)", ["plant.area=0.0046"], None),
    ("dt", ["loop.rate_hz=500"], None),
    ("u limit", ["limits.u_max=8.0"], None),
    ("horizon (duration below tF + 0.5 s)", ["loop.duration=2.4"], None),
    ("sim substeps", ["sim.substeps=2"], None),
    ("initial y", None, (1e-6, 0.0, 5.01e5, 5.0e5)),
    ("initial v", None, (0.0, 1e-6, 5.01e5, 5.0e5)),
    ("initial p_P", None, (0.0, 0.0, 5.0100001e5, 5.0e5)),
    ("initial p_N", None, (0.0, 0.0, 5.01e5, 5.0000001e5)),
]


def test_equal_inputs_hit_the_cache():
    arming.clear_cache()
    a = arming.predict(_cfg(), INITIAL)
    assert arming.cache_stats == {"hits": 0, "misses": 1}
    b = arming.predict(_cfg(), tuple(INITIAL))           # a new, equal configuration
    assert arming.cache_stats == {"hits": 1, "misses": 1}
    assert a == b and a is not b
    b["max_abs_u"] = -1.0                                # a caller's copy: the cache keeps its own
    assert arming.predict(_cfg(), INITIAL) == a


@pytest.mark.parametrize("what,sets,initial", READ, ids=[r[0] for r in READ])
def test_a_change_of_each_input_misses_the_cache(what, sets, initial):
    arming.clear_cache()
    base = arming.predict(_cfg(), INITIAL)
    cfg = _cfg(sets or ())
    got = arming.predict(cfg, initial or INITIAL)
    assert arming.cache_stats["misses"] == 2 and arming.cache_stats["hits"] == 0, what
    assert got == arming.predict_by_simulate(cfg, initial or INITIAL)


# read by the bench run, not by the prediction (ideal sensors, friction and valve off, no
# disturbance, in memory): the same key, and the uncached prediction is the same too
NOT_READ = [
    ["sensors.seed=99"], ["sensors.pressure_noise=1000.0"], ["sensors.position_resolution=1.0e-5"],
    ["sensors.ideal=true"], ["plant.coulomb_friction=75.0"], ["plant.static_friction=100.0"],
    ["plant.stribeck_velocity=0.02"], ["plant.valve.bandwidth_hz=80.0"], ["plant.valve.offset=0.01"],
    ["plant.mass=3.3"], ["plant.start=unbalanced"], ["loop.duration=2.9"], ["disturbance=[]"], ["sim.delay_cycles.command=2"], ["controller.estimator=levant"],
    ["record.enabled=true", "record.path=elsewhere.mcap"], ["live.port=9999"], ["serve.idle=safe_value"],
    ["can.channel=vcan9"],
]


@pytest.mark.parametrize("sets", NOT_READ, ids=[s[0] for s in NOT_READ])
def test_what_the_key_leaves_out_does_not_change_the_prediction(sets):
    arming.clear_cache()
    a = arming.predict(_cfg(), INITIAL)
    cfg = _cfg(sets)
    b = arming.predict(cfg, INITIAL)
    assert arming.cache_stats == {"hits": 1, "misses": 1}, sets
    assert b == a == arming.predict_by_simulate(cfg, INITIAL)


def test_the_reference_scan_reads_off_running_maxima():
    def scan(section, period, n):   # the scan as it was written before it was kept
        from epneu_rt.control import reference
        ref = reference.from_config(section)
        y_max = v_max = t_y = t_v = 0.0
        for k in range(n):
            t = k * period
            y, v, _, _ = ref.at(t)
            if abs(y) > y_max:
                y_max, t_y = abs(y), t
            if abs(v) > v_max:
                v_max, t_v = abs(v), t
        return y_max, t_y, v_max, t_v

    arming.clear_cache()
    # whole sections, as a validated configuration gives them (the references take every value)
    sections = [dict(config_mod.SineReference(amplitude=0.04, omega=1.0)),
                dict(config_mod.SmoothStepReference(start_value=0.0, end_value=0.05, start=0.5, duration=2.0))]
    rng = random.Random(3)
    for section in sections:
        for period in (1e-3, 2e-3):
            for n in [5000, 10, 7000, 1, 12001, 3000] + [rng.randrange(1, 13000) for _ in range(5)]:
                assert arming._reference_peaks(section, period, n) == scan(section, period, n), (section, n)


@pytest.mark.parametrize("name", ["bench-family", "eight-cases", "mismatch", "output-feedback"])
def test_the_typed_configuration_is_config_load(name, tmp_path):
    ls = spec_mod.load(str(ROOT / "specs" / f"{name}.yaml"))
    runs = spec_mod.expand(ls)
    for t in tasks_for(ls, runs[:: max(1, len(runs) // 12)], str(tmp_path)):
        want = config_mod.load(t["base"], [*task_mod.forced_sets(None), *t["sets"]])
        got = task_mod.typed_config(t["base"], [*task_mod.forced_params(None), *t["params"]], t["base_text"])
        assert config_mod.as_dict(got) == config_mod.as_dict(want), t["run_id"]
        assert got["_base_dir"] == want["_base_dir"]


def test_a_bad_typed_value_is_the_same_configuration_error():
    from epneu_rt.errors import ConfigError
    with pytest.raises(ConfigError) as a:
        config_mod.load(IDEAL, [*task_mod.forced_sets(None), "controller.tf=-1.0"])
    with pytest.raises(ConfigError) as b:
        task_mod.typed_config(IDEAL, [*task_mod.forced_params(None), ["controller.tf", -1.0]])
    assert str(a.value) == str(b.value)


def test_a_values_json_reads_back_as_epneu_run_reads_it():
    rng = random.Random(26)
    values = [0, -3, 2 ** 62, True, False, None, "auto", "on", "1e5", 0.1, 1e-05, -2.5e-300, 1e300, 3.0,
              [1, 2.5e-7, "x"], {"kind": "sine", "amplitude": 0.04, "omega": 1.0}, {"a": {"b": [1.5, None]}}]
    values += [rng.uniform(-1, 1) * 10 ** rng.randint(-30, 30) for _ in range(2000)]
    values += [math.ldexp(rng.random(), rng.randint(-1000, 1000)) for _ in range(500)]
    for v in values:
        text = json.dumps(v, allow_nan=False)
        typed = json.loads(text)
        cli = config_mod.parse_set(f"k={text}")[1]
        assert cli == typed and type(cli) is type(typed), text


def test_the_kept_riccati_solution_is_the_solved_one():
    """control.design.riccati keeps its solutions per weight (a sweep's worker designs the
    same Q for every run): the same M as solving again, bit for bit, a new array each call,
    and a weight that has no solution still refused each time."""
    from epneu_rt.control import design as dm
    from epneu_rt.errors import DesignError

    for q in ([1.0, 1.0, 1.0], [1e8, 1.778279e7, 1199.29], np.diag([2.0, 3.0, 4.0])):
        first = dm.riccati(q)
        again = dm.riccati(q)
        assert np.array_equal(first, dm._solve_riccati(q)) and np.array_equal(again, first)
        again[0, 0] = -1.0
        assert np.array_equal(dm.riccati(q), first)              # the kept one is not the caller's
        assert np.array_equal(dm.lqr_gain(q), (dm.B.T @ dm._solve_riccati(q)).ravel())
    for _ in range(2):
        with pytest.raises(DesignError):
            dm.riccati([0.0, 0.0, 0.0])

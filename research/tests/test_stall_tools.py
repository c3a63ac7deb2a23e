"""research/stall_trace.py and research/stall_variants.py (docs/control.md, "Round 6b: after a
stall"): the trace runs from any folder and decomposes the 10 ms stall as the doc quotes it,
and the variants' model propagation over a gap matches a plain simulation of the same model."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESEARCH = os.path.join(ROOT, "research")
sys.path.insert(0, RESEARCH)

import stall_variants  # noqa: E402
from epneu_rt import config  # noqa: E402
from epneu_rt.control.model import BenchModel, BenchParams, controller_model_section  # noqa: E402
from epneu_rt.sim.plant import Disturbance, Plant  # noqa: E402


@pytest.mark.parametrize("u", [-2.3, 0.0, 1.1])
def test_the_gap_propagation_matches_the_plant_integrated_with_the_command_held(u):
    """stall_variants.propagate (RK4 at 1 ms) against epneu-rt's own Plant (eq. (1), 4 RK4
    sub-steps a period) over a 20 ms gap from a moving piston under a constant external force
    (the main job's controller model: 4 kg, the polynomials with the flow scale 0.1): y within
    0.1 um, v within 0.01 mm/s, the pressures within 5 Pa."""
    cfg = config.load([os.path.join(ROOT, "configs/sim.yaml")], [], typed=False)
    params = BenchParams.from_config(controller_model_section(cfg["plant"], cfg["controller"]["model"]))
    model = BenchModel(params)
    plant = Plant(params, Disturbance([{"kind": "constant", "amplitude": 400.0}]), 4)
    y0, v0, pP0, pN0 = 0.005, -0.04, 5.6e5, 4.7e5
    plant.reset(y0, v0, pP0, pN0)
    for _ in range(20):
        plant.advance(1e-3, u)
    y, v, pP, pN = stall_variants.propagate(model, y0, v0, pP0, pN0, u, 400.0, 0.02)
    assert abs(y - plant.y) < 1e-7 and abs(v - plant.v) < 1e-5
    assert abs(pP - plant.p_P) < 5.0 and abs(pN - plant.p_N) < 5.0
    assert abs(v - v0) > 1e-3          # the piston did accelerate: the check is not on a state at rest


def test_the_trace_runs_from_anywhere_and_shows_the_shifted_force():
    """The 10 ms stall at 3.0 s on the main job as round 6b traced it, before the notch (round
    6c; today's re-synchronisation): the error at the stall's end is +0.222 mm and v_hat is
    40 mm/s off (held); the oracle sets it right."""
    def run(*extra):
        r = subprocess.run([sys.executable, os.path.join(RESEARCH, "stall_trace.py"), "--duration", "0.01",
                            "--set", "controller.cascade.notch_hz=0", "--summary", *extra],
                           capture_output=True, text=True, timeout=300, cwd="/")
        assert r.returncode == 0, r.stderr[-2000:]
        words = r.stdout.split()
        return {words[i]: float(words[i + 1]) for i in range(0, len(words) - 1, 2)}
    today = run()
    assert today["e_at_end_mm"] == pytest.approx(0.222, abs=0.01)
    assert today["v_err_at_end_mm_s"] == pytest.approx(40.3, abs=3.0)
    assert today["sup_after_tf_mm"] > 0.9
    oracle = run("--oracle", "3")
    assert abs(oracle["v_err_at_end_mm_s"]) < 0.5

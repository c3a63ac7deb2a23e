"""research/control-targets: every run it asks for is a valid configuration, and the family's
figures from a table with known rows."""
import importlib.machinery
import importlib.util
import json
import sys
from pathlib import Path

RESEARCH = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(RESEARCH))
ROOT = RESEARCH.parent


def _module():
    loader = importlib.machinery.SourceFileLoader("control_targets", str(RESEARCH / "control-targets"))
    spec = importlib.util.spec_from_loader("control_targets", loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def test_every_run_of_the_table_is_a_valid_configuration(tmp_path):
    from epneu_rt import config

    ct_ = _module()
    path = str(ROOT / "configs" / "sim.yaml")
    cfg = config.load(path)
    jobs = ct_.jobs_for(path, cfg, [], str(tmp_path))
    names = [j[0] for j in jobs]
    assert len(names) == len(set(names)) == 16 + 2 * (2 + 9) + 2 + 4
    for name, cfg_path, sets, _ in jobs:
        c = config.load(cfg_path, sets)            # raises ConfigError on a bad --set
        if name.startswith("step 150"):
            assert [d["kind"] for d in c["disturbance"]] == ["sine", "step"]
            assert c["disturbance"][1]["amplitude"] == 150.0 and c["disturbance"][1]["at"] == 4.0
        if "safety off" in name:
            assert c["safety"]["enabled"] is False
        if name.startswith("stall 10ms at 3.6"):
            assert c["sim"]["faults"][0]["kind"] == "stall" and c["sim"]["faults"][0]["duration"] == 0.01
        if name.startswith("eight18"):
            assert c["controller"]["kind"] == "ism_sign"
        # the main job commands its load through pid_cylinder, which refuses a step at arming:
        # the steps run as the exact force (the load not commanded), the rest as configured
        if name.startswith("step "):
            assert c["load"]["enabled"] is False and c["plant"]["load_actuator"]["kind"] == "ideal"
        else:
            assert c["load"]["enabled"] is True and c["plant"]["load_actuator"]["kind"] == "pid_cylinder"
    steps = [j for j in ct_.jobs_for(path, cfg, [], str(tmp_path), load_steps="pid_cylinder", only="steps")]
    assert [j[0] for j in steps] == ["step 150 safety on", "step 300 safety on", "step 150 safety off",
                                     "step 300 safety off"]
    for _name, cfg_path, sets, _ in steps:
        assert config.load(cfg_path, sets)["plant"]["load_actuator"]["kind"] == "pid_cylinder"


def test_family_figures_from_known_rows():
    ct_ = _module()
    summaries = [json.dumps({"backend": {"end_stop_hit": hit}}) for hit in (False, False, True, False)]
    tab = {"pass": [True, True, False, False], "summary_json": summaries,
           "tracking.max_abs_sigma_after_tf": [1e-4, 4e-4, 2.5e-3, 8e-4]}
    text, ok = ct_.family_figures(tab)
    assert text == "50.0 % of 4 (2 pass), 75.0 % within 1 mm, worst sup after tF 2.50 mm, end stop in 1"
    assert ok is False

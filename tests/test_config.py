"""Configuration: merge rules, --set, YAML floats, validation messages."""
import pytest

from epneu_rt import config
from epneu_rt.errors import ConfigError


def test_defaults_validate_and_match_table_I():
    cfg = config.build()
    p = cfg["plant"]
    assert (p["friction"], p["polytropic"], p["gas_constant"], p["temperature"], p["mass"], p["area"],
            p["half_volume"]) == (50.0, 1.2, 287.0, 293.0, 3.4, 0.0045, 3.40e-4)
    assert cfg["limits"]["u_max"] == 10.0
    assert cfg["sensors"]["ideal"] is False


def test_embedded_default_file_is_the_default():
    """configs/sim.yaml restates the defaults: loading it changes nothing but record.path/mode."""
    a = config.build()
    b = config.load("configs/sim.yaml")
    for k in ("controller", "reference", "disturbance", "sensors", "plant", "limits", "hal"):
        assert a[k] == b[k], k


def test_set_overrides_and_yaml_values():
    cfg = config.build(sets=["controller.tf=3", "controller.tracking_q=null", "disturbance=[]",
                             "reference={kind: constant, value: 0.02}", "controller.q=[1e3, 1.0e2, 1]"])
    assert cfg["controller"]["tf"] == 3.0
    assert cfg["controller"]["tracking_q"] is None
    assert cfg["disturbance"] == []
    assert cfg["reference"] == {"kind": "constant", "value": 0.02}
    assert cfg["controller"]["q"] == [1000.0, 100.0, 1.0]


def test_kinded_section_merges_within_kind_replaces_across():
    cfg = config.build({"reference": {"amplitude": 0.02}})
    assert cfg["reference"]["kind"] == "sine" and cfg["reference"]["amplitude"] == 0.02
    cfg = config.build({"reference": {"kind": "smooth_step", "end_value": 0.03}})
    assert set(cfg["reference"]) == {"kind", "start_value", "end_value", "start", "duration"}


def test_controller_model_is_partial():
    cfg = config.build({"controller": {"model": {"mass": 4.0}}})
    assert config.controller_plant(cfg)["mass"] == 4.0
    assert config.controller_plant(cfg)["friction"] == 50.0
    assert cfg["plant"]["mass"] == 3.4


@pytest.mark.parametrize("over, key", [
    ({"controller": {"tf": 0}}, "controller.tf"),
    ({"controller": {"tff": 2}}, "controller.tff"),
    ({"plant": {"mass": "heavy"}}, "plant.mass"),
    ({"reference": {"kind": "square"}}, "reference.kind"),
    ({"disturbance": [{"kind": "sine", "amplitude": 1}]}, "disturbance[0].omega"),
    ({"sensors": {"ideal": "yes"}}, "sensors.ideal"),
    ({"controller": {"q": [1, 2]}}, "controller.q"),
])
def test_errors_name_the_key(over, key):
    with pytest.raises(ConfigError) as ei:
        config.build(over)
    assert ei.value.key == key
    assert str(ei.value).startswith(f"config error: {key}: ")
    assert "\n" not in str(ei.value)

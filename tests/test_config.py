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
    """configs/ideal.yaml restates the defaults: loading it changes nothing but record.path/mode."""
    a = config.build()
    b = config.load("configs/ideal.yaml")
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


# --- the schema: all errors, YAML hygiene, typed results -------------------------------
def test_all_errors_are_reported_one_line_each():
    with pytest.raises(ConfigError) as ei:
        config.build({"controller": {"tf": 0, "observer": {"k1": -1}}, "sim": {"faults": [{"kind": "nan"}]},
                      "loop": {"mode": "turbo"}})
    lines = str(ei.value).splitlines()
    assert lines == ["config error: loop.mode: expected one of realtime, fast; got 'turbo'",
                     "config error: controller.tf: must be > 0, got 0",
                     "config error: controller.observer.k1: must be >= 0, got -1",
                     "config error: sim.faults[0].start: required for kind 'nan'"]
    assert ei.value.key == "loop.mode" and [k for k, _ in ei.value.errors][1:] == [
        "controller.tf", "controller.observer.k1", "sim.faults[0].start"]


def test_cross_field_checks_are_in_the_schema():
    """build() (emulator, scripts, tests) checks what cli.cross_check used to."""
    with pytest.raises(ConfigError) as ei:
        config.build({"plant": {"exhaust_pressure": 8e5}, "safety": {"stroke_margin": 0.1, "p_min": 8e5},
                      "loop": {"busy_wait_us": 600}})
    assert [k for k, _ in ei.value.errors] == ["loop.busy_wait_us", "plant.exhaust_pressure",
                                               "safety.stroke_margin", "safety.p_min"]
    with pytest.raises(ConfigError, match="loop.mode: fast"):
        config.build({"hal": {"backend": "socketcan"}, "loop": {"mode": "fast"}})
    with pytest.raises(ConfigError, match="can.dbc: cannot read"):
        config.build({"hal": {"backend": "socketcan"}, "can": {"dbc": "/nonexistent/x.dbc"}}, check_files=True)
    config.build({"hal": {"backend": "socketcan"}, "can": {"dbc": "/nonexistent/x.dbc"}})  # files unchecked


@pytest.mark.parametrize("over, key", [
    ({"plant": {"mass": float("inf")}}, "plant.mass"),
    ({"reference": {"offset": float("nan")}}, "reference.offset"),
    ({"sim": {"faults": [{"kind": "spike", "start": 1.0, "value": float("nan")}]}}, "sim.faults[0].value"),
    ({"can": {"bus_options": {"port": float("inf")}}}, "can.bus_options.port"),
    ({"loop": {"cpu": 1.5}}, "loop.cpu"),
    ({"loop": {"priority": True}}, "loop.priority"),
    ({"controller": {"tf": "2"}}, "controller.tf"),
    ({"disturbance": [{"amplitude": 1.0}]}, "disturbance[0].kind"),
    ({"disturbance": [{"kind": "step", "amplitude": 1.0, "omega": 2.0}]}, "disturbance[0].omega"),
    ({"plant": {"valve": {"damping": 0}}}, "plant.valve.damping"),
    ({"plant": {"start": "midway"}}, "plant.start"),
    ({"sim": {"delay_cycles": {"command": -1}}}, "sim.delay_cycles.command"),
    ({"controller": {"model": {"mass": None}}}, "controller.model.mass"),
])
def test_more_errors_name_the_key(over, key):
    with pytest.raises(ConfigError) as ei:
        config.build(over)
    assert [k for k, _ in ei.value.errors] == [key], str(ei.value)


def test_new_bench_twin_keys_default_to_effect_off():
    p = config.build()["plant"]
    # a bench at rest under a load is in equilibrium: the start's default (issue 12)
    assert (p["coulomb_friction"], p["static_friction"], p["stribeck_velocity"], p["start"]) == (0.0, 0.0, 0.01,
                                                                                              "equilibrium")
    assert p["valve"] == {"bandwidth_hz": 0.0, "damping": 0.7, "dead_zone": 0.0, "offset": 0.0, "flow_scale": 1.0}
    cfg = config.build()
    assert cfg["sim"]["delay_cycles"] == {"command": 0, "measurement": 0}
    assert (cfg["sensors"]["position_offset"], cfg["sensors"]["pressure_offset"]) == (0.0, 0.0)
    assert set(config.DEFAULTS) == set(cfg) - {"_base_dir"}


def test_yaml_duplicate_keys_and_empty_files(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("controller:\n  tf: 2\n  q: [1, 1, 1]\n  tf: 3\n")
    with pytest.raises(ConfigError) as ei:
        config.load(str(f))
    assert ei.value.key == "controller.tf" and "duplicate key" in str(ei.value) and "line 4" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        config.build(sets=["reference={kind: sine, kind: constant}"])
    assert ei.value.key == "reference.kind"
    for text in ("", "# only a comment\n\n"):
        f.write_text(text)
        with pytest.raises(ConfigError) as ei:
            config.load(str(f))
        assert ei.value.key == "--config" and "no configuration" in str(ei.value)


def test_typed_config_is_frozen_and_a_read_only_mapping():
    import json

    cfg = config.build(sets=["sim.faults=[{kind: stuck, start: 0.5}]"], typed=True)
    assert isinstance(cfg, config.Config) and cfg.loop.rate_hz == cfg["loop"]["rate_hz"] == 1000.0
    assert cfg["can"].get("bus_options") == {} and cfg.get("nope", 7) == 7 and "loop" in cfg
    assert cfg.get("_base_dir") == cfg.base_dir is not None
    assert list(cfg) == list(config.DEFAULTS) and len(cfg) == len(config.DEFAULTS)
    assert dict(cfg["loop"].items())["mode"] == "realtime" and set(cfg["reference"].keys()) == {
        "kind", "amplitude", "omega", "offset", "phase"}
    f = cfg["sim"]["faults"][0]
    assert f["kind"] == "stuck" and f.duration == 0.1 and f["value"] is None and len(cfg["sim"]["faults"]) == 1
    assert cfg["controller"]["q"] == [1.0, 1.0, 1.0] and list(cfg["controller"]["q"]) == [1.0, 1.0, 1.0]
    assert cfg["controller"]["model"] == {} and len(cfg["controller"]["model"]) == 0
    with pytest.raises(Exception):
        cfg.loop.rate_hz = 5.0
    with pytest.raises(TypeError):
        cfg["loop"]["rate_hz"] = 5.0
    with pytest.raises(TypeError):
        cfg["controller"]["q"][0] = 5.0
    with pytest.raises(TypeError):
        cfg["disturbance"].append({})
    with pytest.raises(TypeError):
        cfg["can"]["bus_options"]["port"] = 1
    plain = config.as_dict(cfg)
    assert json.loads(json.dumps(plain)) == plain and "_base_dir" not in plain
    assert plain == config.as_dict(config.build(sets=["sim.faults=[{kind: stuck, start: 0.5}]"]))
    assert config.yaml_load(config.dump(cfg)) == plain
    assert cfg == config.as_config(config.build(sets=["sim.faults=[{kind: stuck, start: 0.5}]"]))


def test_replace_builds_a_new_validated_config():
    for typed in (False, True):
        cfg = config.build(typed=typed)
        new = config.replace(cfg, {"record": {"path": "x.mcap"}, "reference": {"kind": "constant"}})
        assert isinstance(new, config.Config) == typed
        assert new["record"]["path"] == "x.mcap" and new["record"]["enabled"] is True
        assert new["reference"] == {"kind": "constant", "value": 0.04}
        assert cfg["record"]["path"] == "runs/run.mcap"
        assert new.get("_base_dir") == cfg.get("_base_dir")
        with pytest.raises(ConfigError, match="record.queue_size"):
            config.replace(cfg, {"record": {"queue_size": 1}})


def test_typed_config_drives_the_simulation_like_the_plain_one():
    from epneu_rt.simulate import simulate

    plain, typed = config.build(), config.build(typed=True)
    a, b = simulate(plain, duration=0.3), simulate(typed, duration=0.3)
    assert a.data.tobytes() == b.data.tobytes()

"""Malformed configurations: every one exits 2 with one line on stderr that names the key.

The matrix calls epneu-run's ``main`` in this process (conftest's ``epneu_run_here``: stdout
and stderr captured, the daemon's log records counted as lines of stderr, as the console
script prints them); the console script itself runs in the other tests here."""
import os

import pytest

from conftest import epneu_run

BAD_YAML = "controller:\n  tf: [2\n"

# (what is written to the file or --set, key that must be named)
CASES = [
    ({"file": "controller:\n  tff: 2\n"}, "controller.tff"),                      # unknown key
    ({"file": "bogus: 1\n"}, "bogus"),                                            # unknown section
    ({"file": "controller:\n  tf: 0\n"}, "controller.tf"),                       # tF = 0
    ({"file": "controller:\n  tf: -1.5\n"}, "controller.tf"),                    # tF < 0
    ({"file": "controller:\n  tf: two\n"}, "controller.tf"),                     # wrong type
    ({"file": "controller:\n  kind: pid\n"}, "controller.kind"),                 # bad choice
    ({"file": "controller:\n  q: [1, 1]\n"}, "controller.q"),                    # wrong length
    ({"file": "controller:\n  q: [1, -1, 1]\n"}, "controller.q[1]"),             # negative weight
    ({"file": "controller:\n  tracking_q: 5\n"}, "controller.tracking_q"),
    ({"file": "controller:\n  observer: {k1: -3}\n"}, "controller.observer.k1"),
    ({"file": "controller:\n  observer: {G: [1, 1, 0]}\n"}, "controller"),      # G B = 0
    ({"file": "controller:\n  observer: {discretisation: tustin}\n"}, "controller.observer.discretisation"),
    ({"file": "controller:\n  differentiator: {L: 0}\n"}, "controller.differentiator.L"),
    ({"file": "controller:\n  model: {mass: 0}\n"}, "controller.model.mass"),
    ({"file": "controller:\n  model: {colour: red}\n"}, "controller.model.colour"),
    ({"file": "reference:\n  kind: square\n"}, "reference.kind"),
    ({"file": "reference:\n  kind: sine\n  frequency: 2\n"}, "reference.frequency"),
    ({"file": "disturbance:\n  - {kind: sine, amplitude: 500}\n"}, "disturbance[0].omega"),
    ({"file": "disturbance: 500\n"}, "disturbance"),
    ({"file": "sensors:\n  ideal: maybe\n"}, "sensors.ideal"),
    ({"file": "sensors:\n  pressure_noise: -1\n"}, "sensors.pressure_noise"),
    ({"file": "limits:\n  u_max: 12\n"}, "limits.u_max"),                       # above the valves' 10 V
    ({"file": "limits:\n  u_max: .nan\n"}, "limits.u_max"),
    ({"file": "plant:\n  phi: [1, 2, 3]\n"}, "plant.phi"),
    ({"file": "plant:\n  exhaust_pressure: 8.0e5\n"}, "plant.exhaust_pressure"),  # cross-field
    ({"file": "loop:\n  rate_hz: 0\n"}, "loop.rate_hz"),
    ({"file": "loop:\n  mode: turbo\n"}, "loop.mode"),
    ({"file": "loop:\n  priority: 120\n"}, "loop.priority"),
    ({"file": "loop:\n  busy_wait_us: 600\n"}, "loop.busy_wait_us"),                # >= half the period
    ({"file": "hal:\n  backend: ethercat\n"}, "hal.backend"),
    ({"file": "hal: {backend: socketcan}\nloop: {mode: fast}\n"}, "loop.mode"),   # fast needs sim
    ({"file": "hal: {backend: socketcan}\ncan: {dbc: /nonexistent/epneu.dbc}\n"}, "can.dbc"),
    ({"file": "can:\n  ids: {sensors: 4096}\n"}, "can.ids.sensors"),
    ({"file": "safety:\n  on_fault: panic\n"}, "safety.on_fault"),
    ({"file": "safety:\n  stroke_margin: 0.1\n"}, "safety.stroke_margin"),
    ({"file": "sim:\n  faults: [{kind: meteor, start: 1}]\n"}, "sim.faults[0].kind"),
    ({"file": "sim:\n  faults: [{kind: nan}]\n"}, "sim.faults[0].start"),
    ({"file": "record:\n  queue_size: 2\n"}, "record.queue_size"),
    ({"file": BAD_YAML}, "--config"),                                             # bad YAML
    ({"file": "- just\n- a list\n"}, "--config"),                                 # not a mapping
    ({"path": "/nonexistent/bench.yaml"}, "--config"),                            # missing file
    ({"set": "controller.tf"}, "controller.tf"),                                  # --set without =
    ({"set": "controller.tf=[1"}, "controller.tf"),                               # --set bad YAML
    ({"set": "controller..tf=1"}, "controller..tf"),
    ({"file": ""}, "--config"),                                                   # empty file
    ({"file": "# only a comment\n"}, "--config"),
    ({"file": "controller:\n  tf: 2\n  tf: 3\n"}, "controller.tf"),             # duplicate key
    ({"file": "plant:\n  mass: .inf\n"}, "plant.mass"),
    ({"file": "plant:\n  valve: {flow_scale: 0}\n"}, "plant.valve.flow_scale"),
    ({"file": "plant:\n  start: midway\n"}, "plant.start"),
    ({"file": "sim:\n  delay_cycles: {measurement: 1.5}\n"}, "sim.delay_cycles.measurement"),
    ({"file": "disturbance:\n  - {kind: sine, amplitude: 1, omega: 1}\n  - {kind: gust}\n"}, "disturbance[1].kind"),
    ({"set": "sensors.position_offset=.nan"}, "sensors.position_offset"),
    ({"set": "controller.compensation.valve_offset=2.0"}, "controller.compensation.valve_offset"),
    ({"set": "controller.compensation.valve_dead_zone=-0.01"}, "controller.compensation.valve_dead_zone"),
    ({"set": "controller.compensation.coulomb_friction=-5"}, "controller.compensation.coulomb_friction"),
    ({"set": "controller.compensation.static_friction=1e6"}, "controller.compensation.static_friction"),
    ({"set": "controller.compensation.stribeck_velocity=0"}, "controller.compensation.stribeck_velocity"),
    ({"set": "controller.compensation.friction_velocity=measured"}, "controller.compensation.friction_velocity"),
    ({"file": "controller:\n  compensation: {null_offset: 0.03}\n"}, "controller.compensation.null_offset"),
]


@pytest.mark.parametrize("case, key", CASES, ids=[k for _, k in CASES])
def test_malformed_config_exits_2_naming_the_key(tmp_path, epneu_run_here, case, key):
    args = ["--duration", "0.1", "--no-record"]
    if "file" in case:
        f = tmp_path / "bad.yaml"
        f.write_text(case["file"])
        args += ["--config", str(f)]
    elif "path" in case:
        args += ["--config", case["path"]]
    else:
        args += ["--set", case["set"]]
    r = epneu_run_here(*args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert f" {key}: " in lines[0] or f" {key} " in lines[0], lines[0]


def test_at_least_30_cases():
    assert len(CASES) >= 30


def test_unreadable_dbc(tmp_path, epneu_run_here):
    if os.geteuid() == 0:
        # root reads mode-000 files; use a directory in place of the file instead
        dbc = tmp_path / "dir.dbc"
        dbc.mkdir()
    else:
        dbc = tmp_path / "x.dbc"
        dbc.write_text("VERSION \"\"\n")
        dbc.chmod(0)
    f = tmp_path / "c.yaml"
    f.write_text(f"hal: {{backend: socketcan}}\ncan: {{dbc: {dbc}}}\n")
    r = epneu_run_here("--config", str(f), "--no-record")
    assert r.returncode == 2 and "can.dbc" in r.stderr


def test_arming_refused_when_infeasible(tmp_path, epneu_run_here):
    r = epneu_run_here("--fast", "--duration", "1", "--no-record", "--set", "controller.tf=0.05",
                       "--set", "reference={kind: constant, value: 0.04}")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to arm" in lines[0] and "would be feasible" in lines[0]


def test_every_problem_is_reported_first_line_names_the_first(tmp_path, epneu_run_here):
    f = tmp_path / "bad.yaml"
    f.write_text("controller:\n  tf: 0\n  observer: {k1: -1}\nsim:\n  faults: [{kind: nan}]\n")
    r = epneu_run_here("--config", str(f), "--no-record")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines == ["epneu-run: config error: controller.tf: must be > 0, got 0",
                     "config error: controller.observer.k1: must be >= 0, got -1",
                     "config error: sim.faults[0].start: required for kind 'nan'"]


def test_print_config_has_every_key_with_its_default(epneu_run_here):
    from epneu_rt import config

    r = epneu_run_here("--print-config")
    assert r.returncode == 0
    data = config.yaml_load(r.stdout)
    assert data == {k: v for k, v in config.build().items() if k != "_base_dir"}
    assert data["plant"]["valve"] == {"bandwidth_hz": 0.0, "damping": 0.7, "dead_zone": 0.0, "offset": 0.0,
                                      "flow_scale": 1.0}
    assert data["sim"]["delay_cycles"] == {"command": 0, "measurement": 0}

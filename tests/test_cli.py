"""End to end through the installed `epneu-run` console script."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import BIN, ROOT, epneu_run
from epneu_rt import config
from epneu_rt.record.cdr import CycleEncoding
from epneu_rt.record.fields import CYCLE_TOPIC, FIELD_INDEX, FIELD_NAMES, FLAG_SAFE_STOP
from epneu_rt.record import read_cycles
from epneu_rt.simulate import simulate


def test_fast_10s_run_writes_10000_messages_and_matches_simulation(tmp_path):
    out, summ = tmp_path / "run.mcap", tmp_path / "s.json"
    r = epneu_run("--config", "configs/ideal.yaml", "--fast", "--duration", "10",
                  "--output", str(out), "--summary", str(summ))
    assert r.returncode == 0, r.stderr
    assert "tracking:" in r.stdout
    s = json.loads(summ.read_text())
    # the mcap reader reads it back: exactly one cycle message per cycle, every schema field,
    # decoded by mcap's own ROS 2 decoder
    from mcap_ros2.decoder import DecoderFactory

    with open(out, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.schema_id: summary.schemas[c.schema_id] for c in summary.channels.values()
                   if c.topic == CYCLE_TOPIC}
        msgs = [d for _s, _c, _m, d in reader.iter_decoded_messages(topics=[CYCLE_TOPIC])]
    assert len(msgs) == 10001           # a message per cycle, then the final safe write
    (schema,) = schemas.values()
    assert schema.encoding == "ros2msg"
    enc = CycleEncoding()
    assert all(hasattr(msgs[0], n) for n in enc.msg_names)
    log = read_cycles(str(out))
    assert log.names == FIELD_NAMES
    # the stored fields as mcap's decoder reads them; the derived ones from them
    assert np.array_equal([log.data[-1][FIELD_INDEX[n]] for n in enc.stored],
                          [getattr(msgs[-1], n) for n in enc.msg_names], equal_nan=True)
    assert log.data[-1][FIELD_INDEX["u_N"]] == msgs[-1].u_cmd_p      # the final safe write: both safe
    assert log.data[-2][FIELD_INDEX["u_N"]] == -msgs[-2].u_cmd_p
    assert s["record"]["messages"] == 10001 and s["timing"]["cycles"] == 10000
    assert s["record"]["rows"] == 10001 and s["record"]["stop_rows"] == 1 and s["record"]["lost"] == 0
    # the summary's tracking figures are the control core's simulation's for the same config
    ref = simulate(config.load("configs/ideal.yaml"), duration=10.0)
    for k in ("sigma_at_tf", "sigma_at_half_tf", "max_abs_sigma_after_tf", "rms_sigma_after_tf"):
        assert s["tracking"][k] == pytest.approx(ref.tracking[k], rel=1e-9), k
    assert s["control"]["total_variation_u"] == pytest.approx(ref.control["total_variation_u"], rel=1e-9)
    # design stored in the summary and the file
    assert [round(v, 4) for v in s["design"]["delta0"]] == [0.9079, 0.8989, 0.2791]
    log = read_cycles(str(out))
    assert log.metadata["design"]["tf"] == 2.0
    assert log.metadata["config"]["controller"]["tf"] == 2.0
    assert not log.truncated
    assert len(log) == 10001


def test_set_changes_take_effect(tmp_path, epneu_run_here):
    summ = tmp_path / "s.json"
    r = epneu_run_here("--fast", "--duration", "1", "--no-record", "--summary", str(summ),
                       "--set", "controller.tf=3", "--set", "reference={kind: constant, value: 0.04}")
    assert r.returncode == 0, r.stderr
    s = json.loads(summ.read_text())
    assert s["design"]["tf"] == 3.0
    assert s["design"]["x0"] == [-0.04, 0.0, 0.0]
    assert s["timing"]["cycles"] == 1000


@pytest.mark.slow
def test_sigterm_during_realtime_run_leaves_readable_file(tmp_path):
    out, summ = tmp_path / "rt.mcap", tmp_path / "s.json"
    # the paper's scenario on the ideal plant (overruns counted: this VM stalls 10-20 ms now and then)
    p = subprocess.Popen([os.path.join(BIN, "epneu-run"), "--config", "configs/ideal.yaml",
                          "--duration", "30", "--output", str(out),
                          "--summary", str(summ)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    # wait until it is armed and cycling
    deadline = time.time() + 30
    while time.time() < deadline and not (out.exists() and out.stat().st_size > 2000):
        time.sleep(0.1)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 0, stderr
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "SIGTERM"
    # it was cycling (how many cycles fit in that second depends on the machine's load: under
    # a 2-core hog it was 275-300, so no count is asserted)
    assert s["timing"]["mode"] == "realtime" and s["timing"]["cycles"] > 0
    log = read_cycles(str(out))
    assert not log.truncated
    assert len(log) == s["record"]["messages"] == s["timing"]["cycles"] + 1
    # the last row is the final safe write (tests/test_stop_row.py), and no fault was raised
    assert log.column("u_P")[-1] == 0.0 and int(log.column("flags")[-1]) & FLAG_SAFE_STOP
    assert s["faults"] == []


def test_print_config_round_trips(epneu_run_here):
    r = epneu_run_here("--print-config", "--set", "controller.tf=4")
    assert r.returncode == 0
    data = config.yaml_load(r.stdout)
    assert data["controller"]["tf"] == 4.0
    assert config.build(data)["controller"]["tf"] == 4.0


def test_rotation_by_time_through_the_cli(tmp_path, epneu_run_here):
    out = tmp_path / "rot.mcap"
    r = epneu_run_here("--fast", "--duration", "3", "--output", str(out), "--set", "record.rotate_s=1")
    assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in tmp_path.glob("rot*.mcap"))
    assert files == ["rot.001.mcap", "rot.002.mcap", "rot.mcap"]
    log = read_cycles(str(out))
    assert len(log) == 3001 and len(log.files) == 3   # the final safe write in the last file
    t = log.column("t")
    assert t[0] == 0.0 and abs(t[-1] - 2.999) < 1e-9

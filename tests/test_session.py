"""The session API (epneu_rt/session.py): one experiment in process, the Summary it hands back
equal to what the epneu-run console script writes, the stages' stop path, and the parts the
entry points share (configuration sources, path checks, locks)."""
import json
import os
import signal

import pytest

from conftest import ROOT, epneu_run
from epneu_rt import session
from epneu_rt.errors import ConfigError
from epneu_rt.runtime.signals import StopRequest

SIM = os.path.join(ROOT, "configs", "sim.yaml")
FAST_1S = ("loop.mode=fast", "record.enabled=false", "loop.duration=1.0")


def test_the_summary_in_process_equals_the_file_epneu_run_writes(tmp_path, capsys):
    s = session.run_experiment(session.ConfigSource((SIM,), FAST_1S).load())
    assert capsys.readouterr().out == ""          # the session prints nothing; the entry point does
    path = tmp_path / "s.json"
    r = epneu_run("--config", SIM, "--fast", "--no-record", "--duration", "1", "--quiet", "--summary", str(path))
    assert r.returncode == s.exit_code() == session.EXIT_OK, r.stderr
    want, got = json.loads(path.read_text()), s.to_json()
    assert list(got) == list(want)                 # the same sections, in the same order
    for section in ("design", "arming", "tracking", "control", "faults", "backend", "stop_reason"):
        assert got[section] == want[section], section
    assert got["timing"]["cycles"] == want["timing"]["cycles"] == 1000
    assert s.problem() is None


def test_a_fault_is_exit_3_with_its_line_and_the_written_summary_reads_back(tmp_path):
    cfg = session.ConfigSource(None, (*FAST_1S, "sim.faults=[{kind: nan, start: 0.5, duration: 0.1}]")).load()
    s = session.run_experiment(cfg)
    assert s.exit_code() == session.EXIT_FAULT
    assert s.problem().startswith("1 fault(s), first at t = 0.5000 s: non_finite"), s.problem()
    s.write(str(tmp_path / "s.json"))
    assert json.loads((tmp_path / "s.json").read_text()) == s.to_json()
    assert s.to_json()["faults"][0]["kind"] == "non_finite"


def test_a_stop_before_the_loop_ends_safely_with_a_summary_and_no_cycle():
    stop = StopRequest()           # not installed: nothing process-wide changes
    stop._on_stop(signal.SIGTERM, None)
    sess = session.Session(session.ConfigSource(None, FAST_1S).load(), stop)
    s = sess.execute()
    assert s.stop_reason == "SIGTERM" and s.timing["cycles"] == 0
    assert s.arming is None and sess.recorder is None   # no prediction, no log once stopped
    assert s.exit_code() == session.EXIT_OK


def test_a_bench_that_does_not_open_is_bench_unavailable():
    # a real CAN backend on an interface that does not exist (and, here, no AF_CAN at all)
    cfg = session.ConfigSource(None, (*FAST_1S, "loop.mode=realtime", "hal.backend=socketcan",
                                      "can.interface=socketcan", "can.channel=epneu-none0")).load()
    with pytest.raises(session.BenchUnavailable, match=r"^cannot open the bench \(socketcan\): "):
        session.run_experiment(cfg)


def test_config_source_orders_files_options_overrides_then_more():
    sets = session.command_line_sets(duration=2.0, fast=True, no_record=True)
    assert sets == ["loop.duration=2.0", "loop.mode=fast", "record.enabled=false"]
    src = session.ConfigSource((SIM,), (*sets, "loop.duration=3"))
    cfg = src.load("controller.tf=1.5")
    assert cfg["loop"]["duration"] == 3.0 and cfg["loop"]["mode"] == "fast" and not cfg["record"]["enabled"]
    assert cfg["controller"]["tf"] == 1.5
    assert src.load("loop.duration=4")["loop"]["duration"] == 4.0   # the later override wins


@pytest.mark.parametrize("output", ["", "logs/"])
def test_an_output_that_names_no_file_is_refused_naming_the_option(output):
    with pytest.raises(ConfigError, match="--output"):
        session.command_line_sets(output=output)


def test_check_paths_names_the_key_and_refuses_special_files(tmp_path):
    cfg = session.ConfigSource(None, FAST_1S).load(f"record.path={tmp_path / 'new' / 'a.mcap'}",
                                                   "record.enabled=true")
    session.check_paths(cfg, str(tmp_path / "s.json"))
    assert (tmp_path / "new").is_dir()            # the folder is made
    with pytest.raises(ConfigError, match="^config error: --summary: .*is a directory"):
        session.check_paths(cfg, str(tmp_path))
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="record.path: .*a FIFO, not a regular file"):
        session.check_paths(session.ConfigSource(None, FAST_1S).load(f"record.path={fifo}", "record.enabled=true"), None)


def test_only_a_can_bench_takes_the_bench_lock(tmp_path):
    sim = session.ConfigSource(None, FAST_1S).load()
    assert session.bench_lock(sim) is None
    can = session.ConfigSource(None, ("hal.backend=socketcan", "can.interface=virtual", "can.channel=sess-test")).load()
    lock = session.bench_lock(can)
    assert "sess-test" in lock.what and "virtual" in lock.what

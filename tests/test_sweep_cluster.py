"""epneu-sweep on a real cluster: a `dask scheduler` and two `dask worker` processes on
127.0.0.1 (random free ports), a small sweep through --scheduler, rows identical to the
embedded LocalCluster's; the processes are stopped whatever happens."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from epneu_rt import sweep
from epneu_rt.sweep import results

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SIM = ROOT / "configs" / "ideal.yaml"

SPEC = f"""
name: cluster
base: {SIM}
overrides: {{loop.duration: 1.0}}
grid:
  controller.tf: [0.5, 0.75]
  reference: [{{kind: sine, amplitude: 0.04, omega: 1.0}}, {{kind: constant, value: 0.04}}]
collect: [tracking.max_abs_sigma_after_tf, tracking.sigma_at_tf, control.max_abs_u, control.total_variation_u,
          design.delta0, timing.cycles]
bounds: ["tracking.max_abs_sigma_after_tf <= 5e-4"]
"""
COMPARED = ["run_id", "index", "controller.tf", "reference", "tracking.max_abs_sigma_after_tf",
            "tracking.sigma_at_tf", "control.max_abs_u", "control.total_variation_u", "design.delta0",
            "timing.cycles", "pass", "exit_code", "error", "status"]


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 15
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


@pytest.mark.slow
def test_a_sweep_through_a_real_scheduler_equals_the_embedded_one(tmp_path):
    spec = tmp_path / "cluster.yaml"
    spec.write_text(SPEC)
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = []
    logs = []
    try:
        log = open(tmp_path / "scheduler.log", "w")
        logs.append(log)
        procs.append(subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)], stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path, env=env))
        deadline = time.monotonic() + 60
        while not sched_file.exists() or not sched_file.read_text().strip():
            assert procs[0].poll() is None, (tmp_path / "scheduler.log").read_text()
            assert time.monotonic() < deadline, "the scheduler did not start"
            time.sleep(0.2)
        time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:"), address
        for i in range(2):
            log = open(tmp_path / f"worker{i}.log", "w")
            logs.append(log)
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                 "--nworkers", "1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--name", f"w{i}"],
                stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path, env=env))
        from distributed import Client
        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=90)
            workers = c.scheduler_info(n_workers=-1)["workers"]
            assert len(workers) == 2 and all(w.startswith("tcp://127.0.0.1:") for w in workers)
        # every socket the scheduler, the nannies and the workers listen on is on the loopback
        import psutil
        tree = [psutil.Process(p.pid) for p in procs]
        tree += [c for t in tree for c in t.children(recursive=True)]
        listening = [c.laddr for t in tree for c in t.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        assert len(listening) >= 5 and all(a.ip == "127.0.0.1" for a in listening), listening

        out_cluster = tmp_path / "on-cluster"
        assert sweep.main([str(spec), "--out", str(out_cluster), "--scheduler", address, "--no-figures"]) == 0
        clustered = pq.read_table(out_cluster / results.TABLE).to_pylist()
        assert len(clustered) == 4
        # the runs went to the two dask worker processes, not to this one
        assert all(r["worker"].rsplit(":", 1)[1] != str(os.getpid()) for r in clustered)
        assert len({r["worker"] for r in clustered}) == 2, [r["worker"] for r in clustered]
    finally:
        _stop(procs)
        for log in logs:
            log.close()
    for p in procs:
        assert p.poll() is not None

    out_local = tmp_path / "embedded"
    assert sweep.main([str(spec), "--out", str(out_local), "--workers", "2", "--no-figures"]) == 0
    local = pq.read_table(out_local / results.TABLE).to_pylist()
    assert [{k: r[k] for k in COMPARED} for r in clustered] == [{k: r[k] for k in COMPARED} for r in local]
    assert all(r["timing.cycles"] == 1000 for r in local) and any(r["exit_code"] == 0 for r in local)
    for a, b in zip(clustered, local):   # the whole summary but the wall clock's figures
        sa, sb = json.loads(a["summary_json"]), json.loads(b["summary_json"])
        for section in ("design", "arming", "tracking", "control", "faults"):
            assert sa[section] == sb[section]


def test_an_unreachable_scheduler_is_an_error_not_a_hang(tmp_path, capsys, monkeypatch):
    import socket
    spec = tmp_path / "cluster.yaml"
    spec.write_text(SPEC)
    with socket.socket() as s:      # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    from epneu_rt.sweep import engine
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 3.0)
    code = sweep.main([str(spec), "--out", str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("epneu-sweep: --scheduler: cannot use the cluster"), err
    assert time.monotonic() - t0 < 30


@pytest.mark.slow
def test_the_embedded_cluster_listens_on_the_loopback_only():
    import psutil

    from epneu_rt.sweep.engine import Engine

    with Engine(workers=2) as eng:
        assert eng.n_workers == 2
        me = psutil.Process()
        tree = [me, *me.children(recursive=True)]
        listening = [c.laddr for t in tree for c in t.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        assert len(listening) >= 3 and all(a.ip == "127.0.0.1" for a in listening), listening
        assert all(a.port != 8787 for a in listening)   # no dashboard on the default port


@pytest.mark.slow
def test_a_task_whose_worker_dies_is_a_lost_row_not_a_crash():
    import dask
    import distributed  # noqa: F401  (its defaults in dask's config first: set()'s exit would drop them)

    from epneu_rt.sweep.engine import Engine
    from epneu_rt.sweep.task import run_task

    ok = {"run_id": "ok", "base": str(SIM), "sets": ["loop.duration=0.2"], "mcap": None}
    got = []
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with Engine(workers=1) as eng:
            # the worker process ends in the middle of the task (os._exit: as a segfault or the OOM killer)
            eng.map([{"run_id": "dies"}], got.append,
                    fn=lambda task: os._exit(1) if task["run_id"] == "dies" else None)
            eng.client.wait_for_workers(1, timeout=60)    # the nanny starts a new worker
            eng.map([ok], got.append, fn=run_task)         # and the sweep goes on
    assert got[0]["run_id"] == "dies" and got[0]["status"] == "lost" and got[0]["exit_code"] is None
    assert "KilledWorker" in got[0]["error"], got[0]["error"]
    assert got[1]["run_id"] == "ok" and got[1]["exit_code"] == 0


def test_batch_size_keeps_eight_tasks_a_worker_and_at_most_the_cap():
    from epneu_rt.sweep.engine import BATCH_MAX, batch_size

    assert batch_size(1, 2) == batch_size(15, 2) == 1
    assert batch_size(160, 2) == 10
    assert batch_size(1000, 2) == BATCH_MAX == 16
    assert batch_size(10_000, 100) == 12
    for n in (1, 7, 33, 1000):
        for w in (1, 2, 5):
            b = batch_size(n, w)
            assert 1 <= b <= BATCH_MAX and (b == 1 or n // b >= 8 * w)


def _echo(task):
    import os
    return {"run_id": task["run_id"], "exit_code": 0, "worker": os.getpid()}


@pytest.mark.slow
def test_runs_batched_into_dask_tasks_each_come_back_once_and_a_lost_batch_is_each_run_lost():
    import dask
    import distributed  # noqa: F401  (as above)

    from epneu_rt.sweep.engine import Engine

    tasks = [{"run_id": f"r{i}"} for i in range(23)]
    got = []
    with Engine(workers=2) as eng:
        eng.map(tasks, got.append, fn=_echo, batch=4)
    assert sorted(r["run_id"] for r in got) == sorted(t["run_id"] for t in tasks)
    assert len({r["worker"] for r in got}) == 2            # both workers had batches
    # the runs of one batch come back together, in their order
    pos = {r["run_id"]: i for i, r in enumerate(got)}
    for b in range(0, 23, 4):
        ids = [f"r{i}" for i in range(b, min(b + 4, 23))]
        assert [pos[i] for i in ids] == list(range(pos[ids[0]], pos[ids[0]] + len(ids)))
    lost = []
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with Engine(workers=1) as eng:
            eng.map([{"run_id": "a"}, {"run_id": "dies"}, {"run_id": "c"}], lost.append,
                    fn=lambda task: os._exit(1) if task["run_id"] == "dies" else _echo(task), batch=3)
    assert [r["run_id"] for r in lost] == ["a", "dies", "c"]
    assert all(r["status"] == "lost" and r["exit_code"] is None and "KilledWorker" in r["error"] for r in lost)

"""The engine: Dask distributed. An embedded LocalCluster by default (one worker process per
core, one thread each, on 127.0.0.1, no dashboard), or an existing scheduler's address."""
from __future__ import annotations

import logging
import os
import sys
import time
from typing import Callable

from .task import run_task, warm_up

CONNECT_TIMEOUT_S = 30.0   # --scheduler: connecting, and waiting for a first worker
#: runs per Dask task, at most. A task costs the scheduler, the client and the worker a few ms
#: of CPU each (docs/sweeps.md, "What a run costs"), on the cores the runs use; a run is
#: ~0.1 s. Batches of up to 16 (about 2 s of work) make that cost negligible while a sweep
#: still has >= 8 batches per worker to balance (:func:`batch_size`).
BATCH_MAX = 16


def batch_size(n_tasks: int, n_workers: int) -> int:
    """Runs per Dask task: at least 8 tasks per worker, at most :data:`BATCH_MAX` runs each."""
    return max(1, min(BATCH_MAX, n_tasks // (8 * max(1, n_workers))))


def run_batch(tasks: list[dict], fn: Callable[[dict], dict] = run_task) -> list[dict]:
    """``fn`` of each task in turn, in the worker: one Dask task for several runs."""
    return [fn(t) for t in tasks]


class EngineError(Exception):
    """The cluster is there but cannot run the tasks (e.g. its workers lack epneu-rt)."""


class Engine:
    """``with Engine(workers=N) as e: e.map(tasks, on_result)``."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None,
                 connect_timeout: float | None = None):
        self.workers_asked = workers
        self.scheduler = scheduler
        self.connect_timeout = CONNECT_TIMEOUT_S if connect_timeout is None else connect_timeout
        self.cluster = None
        self.client = None
        self.startup_s = 0.0

    def __enter__(self) -> "Engine":
        from distributed import Client, LocalCluster

        t0 = time.perf_counter()
        if self.scheduler:
            self.client = Client(self.scheduler, timeout=self.connect_timeout)
            self.client.wait_for_workers(1, timeout=self.connect_timeout)
        else:
            n = self.workers_asked or os.cpu_count() or 1
            try:
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                            scheduler_port=0, dashboard_address=None,
                                            # no dashboard; the scheduler's small HTTP server
                                            # (health, metrics) on a free loopback port, not :8787
                                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                            silence_logs=logging.ERROR)
            except (RuntimeError, OSError) as exc:
                cause = exc.__cause__ or exc
                raise EngineError(f"{exc} ({type(cause).__name__}: {cause})") from None
            self.client = Client(self.cluster)
            self.client.wait_for_workers(n, timeout=120)
        try:
            self.client.run(warm_up)
        except Exception as exc:
            self.__exit__(None, None, None)
            raise EngineError(f"the workers cannot run epneu-rt ({type(exc).__name__}: {exc}); "
                              "install the same epneu-rt in the workers' environment") from None
        self.startup_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc):
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def describe(self) -> str:
        where = f"scheduler {self.scheduler}" if self.scheduler else "embedded LocalCluster"
        return f"{self.n_workers} worker(s), {where}"

    def map(self, tasks: list[dict], on_result: Callable[[dict], None], progress: bool = False,
            fn: Callable[[dict], dict] = run_task, batch: int | None = None) -> None:
        """Run every task; ``on_result(result)`` in the order they complete (the runs of a
        Dask task in their order). ``batch``: runs per Dask task (default :func:`batch_size`).
        A task that the engine loses (its worker died too often, cancelled) comes back as a
        result with ``exit_code`` None and ``status`` "lost" (each of its runs)."""
        from distributed import as_completed

        if not tasks:
            return
        size = batch or batch_size(len(tasks), self.n_workers)
        batches = [tasks[i:i + size] for i in range(0, len(tasks), size)]
        stamp = f"{os.getpid()}-{time.monotonic_ns()}"
        keys = [f"epneu-run-{b[0]['run_id']}-{len(b)}-{stamp}" for b in batches]
        futures = self.client.map(run_batch, batches, [fn] * len(batches), key=keys, pure=False)
        by_key = {f.key: b for f, b in zip(futures, batches)}
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(tasks), file=sys.stdout, unit="run", dynamic_ncols=True, leave=False)
        try:
            for fut, res in as_completed(futures, with_results=True, raise_errors=False):
                if isinstance(res, BaseException) or fut.status == "error":
                    exc = res if isinstance(res, BaseException) else fut.exception()
                    res = [{"run_id": t["run_id"], "exit_code": None, "status": "lost",
                            "error": f"engine: {type(exc).__name__}: {exc}", "summary": None,
                            "wall_s": None, "worker": None} for t in by_key[fut.key]]
                fut.release()
                for r in res:
                    on_result(r)
                if bar is not None:
                    bar.update(len(res))
        except BaseException:
            self.client.cancel(futures)
            raise
        finally:
            if bar is not None:
                bar.close()

"""``epneu-sweep``: sweeps and Monte Carlo studies of ``epneu-run --fast``, on Dask.

    epneu-sweep SPEC.yaml [--out DIR] [--workers N] [--scheduler ADDRESS] [--resume] [--draws N]

The spec (:mod:`epneu_rt.sweep.spec`) names a base configuration, overrides, a grid and/or
random draws, the summary keys to collect and the bounds that make a run pass. Every run is
the code path of ``epneu-run --fast --summary`` (:mod:`epneu_rt.sweep.task`), in a Dask
worker: an embedded LocalCluster (one process per core) or an existing scheduler. One row per
run in DIR/results.parquet and DIR/results.csv, a summary printed (and in DIR/summary.txt), a
markdown table (DIR/table.md), figures (a heatmap for a 2-D grid, histograms and CDFs for
Monte Carlo draws).

Exit codes: 0 the sweep completed (whatever the runs' pass/fail: see the table), 2 an invalid
spec or option (one line naming the key), 1 runs lost by the engine (a worker died), or the
cluster could not be reached, 130 interrupted by SIGINT or SIGTERM (the rows done so far are
written: --resume).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time

from ..errors import ConfigError, MissingExtra, require_extra
from ..runtime.outputs import check_output
from . import results
from .spec import LoadedSpec, SpecError, expand
from .spec import load as load_spec

EXIT_OK, EXIT_ERROR, EXIT_SPEC, EXIT_INTERRUPTED = 0, 1, 2, 130
CHECKPOINT_S = 30.0


def parse_args(argv):
    p = argparse.ArgumentParser(prog="epneu-sweep", description=__doc__.splitlines()[0].replace("``", ""))
    p.add_argument("spec", metavar="SPEC.yaml", help="the sweep specification")
    p.add_argument("--out", help="folder for the table and figures (default: runs/sweeps/NAME)")
    p.add_argument("--workers", type=int, help="worker processes of the embedded cluster (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="use an existing Dask cluster (tcp://HOST:8786)")
    p.add_argument("--resume", action="store_true", help="keep the completed rows of the table in --out")
    p.add_argument("--no-figures", action="store_true", help="write no figures")
    p.add_argument("--draws", type=int, metavar="N",
                   help="this sweep's draws.n instead of the spec's (e.g. 500 for 1000 benches of a 2-point grid)")
    return p.parse_args(argv)


def with_draws(ls: LoadedSpec, n: int) -> LoadedSpec:
    """``ls`` with draws.n = n (``--draws``); SpecError if the spec has no draws or would then
    exceed its max_runs."""
    from .spec import _check_size

    if ls.spec.draws is None:
        raise SpecError("--draws", "the spec has no draws to count")
    spec = ls.spec.model_copy(update={"draws": ls.spec.draws.model_copy(update={"n": n})})
    try:
        _check_size(spec)
    except SpecError as exc:
        raise SpecError("--draws", f"{n}: {exc.problem}") from None
    ls.spec = spec
    return ls


def typed_params(ls: LoadedSpec, run) -> list[list]:
    """The run's ``--set`` items (:attr:`Run.sets`: the overrides, then its grid and draw
    values) as [dotted key, value] pairs, each value as ``epneu-run`` parses its JSON text (a
    JSON round trip: the YAML of JSON reads the same numbers, strings and mappings;
    tests/test_sweep_speed.py)."""
    items = [*ls.spec.overrides.items(), *run.params.items()]
    return [[k, json.loads(json.dumps(v, allow_nan=False))] for k, v in items]


def tasks_for(ls: LoadedSpec, runs, out: str) -> list[dict]:
    base_text = ls.base_text   # as read (bounded) and hashed by load_spec: the runs use what was checked
    mcap_dir = os.path.abspath(os.path.join(out, "mcap"))
    return [{"run_id": r.run_id, "base": ls.base, "base_text": base_text, "sets": r.sets,
             "params": typed_params(ls, r),
             "mcap": os.path.join(mcap_dir, f"{r.run_id}.mcap") if ls.spec.keep_mcap else None} for r in runs]


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)

    def refuse(msg):
        print(f"epneu-sweep: {msg}", file=sys.stderr)
        return EXIT_SPEC

    try:   # the optional parts a sweep runs on (pyproject: [sweep]), named before anything is read
        require_extra("sweep", "epneu-sweep", "dask", "distributed", "pyarrow",
                      *(() if args.no_figures else ("matplotlib",)))
    except MissingExtra as exc:
        return refuse(str(exc))
    if args.workers is not None and args.workers < 1:
        return refuse(f"--workers: must be at least 1, got {args.workers}")
    if args.workers is not None and args.scheduler:
        return refuse("--workers: the cluster at --scheduler has its own workers")
    if args.scheduler is not None and not args.scheduler.strip():
        return refuse("--scheduler: expected an address such as tcp://127.0.0.1:8786")
    if args.draws is not None and args.draws < 1:
        return refuse(f"--draws: must be at least 1, got {args.draws}")
    try:
        ls = load_spec(args.spec)
        if args.draws is not None:
            ls = with_draws(ls, args.draws)
    except SpecError as exc:
        return refuse(str(exc))
    out = args.out or os.path.join("runs", "sweeps", ls.name)
    if not args.out:   # the spec's name is one folder inside runs/sweeps (load_spec checked it): never outside
        top = os.path.abspath(os.path.join("runs", "sweeps"))
        if os.path.dirname(os.path.abspath(out)) != top:
            return refuse(f"name: {ls.name!r} would write outside {top}")
    if os.path.exists(out) and not os.path.isdir(out):
        return refuse(f"--out: {out} is not a folder")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        return refuse(f"--out: cannot create {out}: {exc.strerror or exc}")
    if not os.access(out, os.W_OK | os.X_OK):
        return refuse(f"--out: cannot write to {out}")
    # the files written there are regular files (or not there yet): a FIFO left at DIR/table.md
    # would block the sweep at its end, a device would be replaced (as epneu-run's outputs)
    for name in (results.TABLE, results.CSV, results.MARKDOWN, results.SUMMARY):
        try:
            check_output("--out", os.path.join(out, name), need_free=0)
        except ConfigError as exc:
            return refuse(f"--out: {exc.problem}")
    # SIGTERM (a batch system's cancel, `kill`) stops the sweep as Ctrl-C does: the rows done
    # are written, --resume goes on from there
    def on_term(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        return sweep(ls, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                     figures=not args.no_figures)
    finally:
        signal.signal(signal.SIGTERM, previous)


def sweep(ls: LoadedSpec, out: str, *, workers=None, scheduler=None, resume=False, figures=True,
          progress=None) -> int:
    from .engine import Engine, EngineError

    t0 = time.perf_counter()
    runs = expand(ls)
    old = {}
    if resume:
        try:
            old = {r["run_id"]: r for r in results.read(out) if r.get("status") == "done"}
        except Exception as exc:  # an unreadable table: say so, start afresh
            print(f"epneu-sweep: --resume: cannot read {os.path.join(out, results.TABLE)} ({exc}); "
                  "running every row", file=sys.stderr)
    rows: dict[int, dict] = {}
    for r in runs:
        if r.run_id in old:
            rows[r.index] = results.reuse_row(ls, r, old[r.run_id])
    resumed = len(rows)
    todo = [r for r in runs if r.index not in rows]
    by_id = {r.run_id: r for r in todo}
    progress = sys.stdout.isatty() if progress is None else progress
    engine_desc = "no engine (all rows resumed)"
    last = [time.monotonic()]

    def ordered():
        return [rows[i] for i in sorted(rows)]

    def on_result(res):
        run = by_id[res["run_id"]]
        rows[run.index] = results.make_row(ls, run, res)
        if time.monotonic() - last[0] > CHECKPOINT_S:   # --resume picks up from here after a crash
            results.write(ls, ordered(), out)
            last[0] = time.monotonic()

    interrupted = False
    if todo:
        try:
            with Engine(workers=workers, scheduler=scheduler) as eng:
                engine_desc = eng.describe()
                eng.map(tasks_for(ls, todo, out), on_result, progress=progress)
        except KeyboardInterrupt:
            interrupted = True
        except (OSError, EngineError) as exc:   # the scheduler cannot be reached (OSError, TimeoutError)
            results.write(ls, ordered(), out)
            print(f"epneu-sweep: --scheduler: cannot use the cluster at {scheduler}: {exc}" if scheduler else
                  f"epneu-sweep: cannot start the embedded cluster: {exc}", file=sys.stderr)
            return EXIT_ERROR
    done = ordered()
    files = results.write(ls, done, out)
    if interrupted:
        print(f"epneu-sweep: interrupted: {len(done)} of {len(runs)} rows written to {files[0]} "
              "(run again with --resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    md = os.path.join(out, results.MARKDOWN)
    with open(md, "w", encoding="utf-8") as fh:
        fh.write(results.markdown(ls, done))
    files.append(md)
    if figures:
        files += results.figures(ls, done, out)
    text = results.summary_text(ls, done, ran=len(todo), resumed=resumed, engine=engine_desc,
                                wall_s=time.perf_counter() - t0, out=out, files=files, runs=runs)
    with open(os.path.join(out, results.SUMMARY), "w", encoding="utf-8") as fh:
        fh.write(text + "\n")
    print(text, flush=True)
    lost = sum(1 for r in done if r.get("status") == "lost")
    return EXIT_ERROR if lost else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())

"""One run of a sweep, in a Dask worker: the code path of ``epneu-run --fast --summary FILE``.

:func:`run_task` builds the configuration as ``epneu-run`` does — defaults, the base file, then
each ``--set`` merged in order (``loop.mode=fast``, recording off or to the sweep's
``mcap/RUN_ID.mcap`` with ``keep_mcap``, the spec's overrides, the run's values), validated
with the cross-field checks — but without YAML text per run: the base file is read and merged
once per worker process (:func:`base_data`), and each run's values arrive as typed data
(``task["params"]``: the values ``epneu-run --set K=JSON`` would parse, :func:`typed_config`).
It runs in this process through :func:`epneu_rt.session.run_experiment`, which hands back the
:class:`~epneu_rt.session.Summary` (its JSON is the file ``epneu-run --summary`` writes). The
session installs nothing process-wide (no signal handler: its StopRequest is not installed;
``gc`` is re-enabled, the realtime set-up is not applied in simulated time) and prints nothing,
so a worker process runs one task after another. Whatever happens, the result is a row: an
exit code and an error text, never an exception.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import time

from ..session import EXIT_CONFIG, EXIT_ERROR, EXIT_OK


def forced_sets(mcap_path: str | None) -> list[str]:
    """What ``epneu-run --fast --no-record`` (or ``--output PATH``) adds to the configuration."""
    sets = ["loop.mode=fast"]
    sets.append("record.enabled=false" if mcap_path is None else f"record.path={json.dumps(mcap_path)}")
    return sets


def forced_params(mcap_path: str | None) -> list[tuple[str, object]]:
    """:func:`forced_sets` as typed (dotted key, value) pairs."""
    return [("loop.mode", "fast"),
            ("record.enabled", False) if mcap_path is None else ("record.path", mcap_path)]


_BASES: dict = {}      # per worker process: (base path, its text) -> (merged plain data, base_dir)


def base_data(base: str | None, base_text: str | None = None) -> tuple[dict, str | None]:
    """The defaults with the base file merged over them (plain data, as ``config.load``
    merges it) and the folder relative names resolve against; read once per process."""
    from .. import config as config_mod

    key = (base, base_text)
    got = _BASES.get(key)
    if got is None:
        if base is None:
            got = (config_mod.as_dict(config_mod.DEFAULTS), None)
        else:
            got = (config_mod.merge(config_mod.as_dict(config_mod.DEFAULTS), config_mod.load_file(base)),
                   os.path.dirname(os.path.abspath(base)))
        _BASES.clear()          # a worker serves one sweep at a time: keep one base
        _BASES[key] = got
    return got


def merge_params(data: dict, params) -> dict:
    """``data`` with each (dotted key, value) merged in order, as ``--set key=value`` merges it
    (``config.merge`` of the nested value), copying only the sections a key touches."""
    from .. import config as config_mod

    out = dict(data)
    for dotted, value in params:
        first, *rest = dotted.split(".")
        for part in reversed(rest):
            value = {part: value}
        out[first] = config_mod.merge(out[first], value, first) if first in out else config_mod.merge({}, value)
    return out


def typed_config(base: str | None, params, base_text: str | None = None):
    """The validated :class:`~epneu_rt.config.Config` of ``epneu-run --config BASE --set ...``
    with ``params`` [(dotted key, value)] as the ``--set`` items (ConfigError as there)."""
    from .. import config as config_mod

    data, base_dir = base_data(base, base_text)
    return config_mod.validate(merge_params(data, params), base_dir=base_dir or os.getcwd(), check_files=True)


def run_task(task: dict) -> dict:
    """task: ``{"run_id", "base", "sets", "mcap"}`` and, from :func:`epneu_rt.sweep.tasks_for`,
    ``"params"`` (the same items as typed (key, value) pairs; without it the ``sets`` text is
    parsed). Returns ``{"run_id", "exit_code", "error", "summary" (dict or None), "wall_s",
    "cpu_s" (the worker process's CPU time), "worker"}``."""
    from .. import config as config_mod
    from .. import session
    from ..errors import ArmingError, ConfigError
    from ..record import RecordingError
    from ..runtime.locks import LockHeld

    t0, c0 = time.perf_counter(), time.process_time()
    code, error, summary = EXIT_ERROR, None, None
    tmp = None
    try:
        base = task["base"]
        if base is not None and not os.path.exists(base) and task.get("base_text") is not None:
            # a worker on another file system: the same file, written to a folder of its own
            tmp = tempfile.mkdtemp(prefix="epneu-sweep-")
            base = os.path.join(tmp, os.path.basename(base))
            with open(base, "w", encoding="utf-8") as fh:
                fh.write(task["base_text"])
        if task.get("params") is None:
            cfg = config_mod.load(base, [*forced_sets(task.get("mcap")), *task["sets"]])
        else:
            cfg = typed_config(base, [*forced_params(task.get("mcap")), *task["params"]], task.get("base_text"))
        if cfg["loop"]["duration"] <= 0:
            raise ConfigError("loop.duration", "must be above 0 in a sweep")
        result = session.run_experiment(cfg)
        code, error, summary = result.exit_code(), result.problem(), result.to_json()
    except (ConfigError, ArmingError, LockHeld) as exc:   # as epneu-run: exit 2, one line
        code, error = EXIT_CONFIG, str(exc)
    except RecordingError as exc:   # as epneu-run: exit 4, the writer could not start
        code, error = session.EXIT_RECORD, str(exc)
    except session.BenchUnavailable as exc:   # as epneu-run: exit 1
        code, error = EXIT_ERROR, str(exc)
    except Exception as exc:   # as epneu-run: exit 1
        code, error = EXIT_ERROR, f"internal error: {type(exc).__name__}: {exc}"
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if code == EXIT_OK:
        error = None
    elif error is None:
        error = f"exit code {code}"
    return {"run_id": task["run_id"], "exit_code": int(code), "error": error, "summary": summary,
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "worker": f"{socket.gethostname()}:{os.getpid()}"}


def warm_up() -> str:
    """Import what a run needs (run once on every worker before the tasks: the first task of
    each worker then costs what the others do), then freeze what the process holds.

    Each run's loop starts with ``gc.collect()`` (no collector pause inside the cycles). In a
    worker that has imported Dask, scipy and pyarrow that full collection walks ~65 000
    long-lived objects: 40-70 ms a call on this machine, more than a third of a run.
    ``gc.freeze()`` after the imports moves them out of the collector's sight (as the serving
    daemon does, epneu_rt/serve/bootstrap.py): a collection then walks only what the runs
    made since, and still frees each run's garbage."""
    import gc

    import scipy.optimize  # noqa: F401  (the equilibrium start's root: once here, not in the first run)

    from .. import arming, assemble, session, simulate  # noqa: F401
    from ..record import producer, ring  # noqa: F401
    from ..runtime import loop  # noqa: F401

    gc.collect()
    gc.freeze()
    return f"{socket.gethostname()}:{os.getpid()}"

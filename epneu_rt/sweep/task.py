"""One run of a sweep, in a Dask worker: the code path of ``epneu-run --fast --summary FILE``.

:func:`run_task` builds the configuration as ``epneu-run`` does (``config.load(base, sets)``,
which runs the cross-field checks too), with ``loop.mode=fast`` and recording off (or to the sweep's
``mcap/RUN_ID.mcap`` with ``keep_mcap``), and runs it in this process through
:func:`epneu_rt.session.run_experiment`, which hands back the :class:`~epneu_rt.session.Summary`
(its JSON is the file ``epneu-run --summary`` writes). The session installs nothing
process-wide (no signal handler: its StopRequest is not installed; ``gc`` is re-enabled, the
realtime set-up is not applied in simulated time) and prints nothing, so a worker process runs
one task after another. Whatever happens, the result is a row: an exit code and an error text,
never an exception.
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


def run_task(task: dict) -> dict:
    """task: ``{"run_id", "base", "sets", "mcap"}``. Returns ``{"run_id", "exit_code", "error",
    "summary" (dict or None), "wall_s", "cpu_s" (the worker process's CPU time), "worker"}``."""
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
        cfg = config_mod.load(base, [*forced_sets(task.get("mcap")), *task["sets"]])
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
    each worker then costs what the others do)."""
    from .. import arming, assemble, session, simulate  # noqa: F401
    from ..runtime import loop  # noqa: F401

    return f"{socket.gethostname()}:{os.getpid()}"

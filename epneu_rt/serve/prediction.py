"""The arming prediction in a worker process, for the daemon's life: seconds of compiled
simulation that would hold the GIL (and so delay the loop) if they ran in a request's thread."""
from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor

from .. import arming
from .. import config as config_mod
from ..errors import ArmingError, DesignError


def _die_with(parent_pid: int) -> None:
    """The prediction worker's initializer: end when the daemon is gone, however it ended
    (SIGKILL included). PR_SET_PDEATHSIG would follow the thread that spawned the worker, which
    may be a request's; a thread that watches the parent's PID follows the process. The
    multiprocessing resource tracker ends by itself once no process holds its pipe."""
    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        os._exit(0)

    threading.Thread(target=watch, name="die-with-the-daemon", daemon=True).start()


def prediction_pool() -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_die_with, initargs=(os.getpid(),))


def warm():
    """Run in the prediction worker once at start-up: import what the prediction needs."""
    from .. import arming as _a  # noqa: F401
    return os.getpid()


def predict(data, base_dir, initial):
    """The arming prediction (worker process): ('ok', prediction) or ('refused', reason).
    ``data``: the configuration as plain data (the typed one holds classes made at run time,
    which do not pickle), validated again here."""
    try:
        cfg = config_mod.validate(data, base_dir=base_dir)
        return "ok", arming.check_feasible(cfg, initial)
    except ArmingError as exc:
        return "refused", str(exc)
    except DesignError as exc:
        return "refused", f"cannot arm: {exc}"

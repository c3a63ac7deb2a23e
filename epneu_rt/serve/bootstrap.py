"""``epneu-run --serve``'s start and end: the checks, the locks and the control socket, the
bench opened once, the prediction's worker and the live view started, then the one loop
(:class:`epneu_rt.runtime.loop.Runtime`, its first segment the idle one) run in the main
thread until ``shutdown`` or a stop signal; then the bench closed."""
from __future__ import annotations

import gc
import logging
import os
import sys
import threading

from .. import session
from ..assemble import build_backend
from ..errors import ConfigError
from ..runtime.locks import LockHeld
from ..runtime.loop import Runtime
from .control_socket import ControlSocket
from .live_bridge import LiveBridge
from .prediction import prediction_pool, warm
from .server import EXIT_CONFIG, EXIT_ERROR, EXIT_OK, Server

log = logging.getLogger("epneu_rt.serve")


def serve_main(cfg, source, stop) -> int:
    """``epneu-run --serve``: exit 0 after ``shutdown`` or a stop signal (a running
    experiment stopped safely, its log closed and its summary written), 2 bad configuration
    or the socket or bench in use, 1 the bench could not be opened."""
    from hal import HalError

    from ..runtime.sdnotify import Notifier

    if cfg["loop"]["mode"] == "fast":
        print("epneu-run: config error: loop.mode: --serve runs in real time (fast mode is for one run)",
              file=sys.stderr)
        return EXIT_CONFIG
    if cfg["safety"]["safe_voltage"] != 0.0:
        # idle writes u = 0, i.e. u_P = u_N = 0 V: the safe state only where 0 V is the valves'
        # closed centre. A valve whose neutral is elsewhere would be driven open between
        # experiments, so refuse it until idle writes the safe value itself.
        print("epneu-run: config error: safety.safe_voltage: --serve idles at 0 V on both valves; "
              f"a safe value of {cfg['safety']['safe_voltage']:g} V is not supported in serve mode",
              file=sys.stderr)
        return EXIT_CONFIG
    server = Server(cfg, source, stop)
    try:
        session.check_paths(cfg, None)   # the experiments' logs go beside record.path
        locks = session.acquire_locks(cfg)
    except (ConfigError, LockHeld) as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    control = None
    try:
        try:
            control = ControlSocket(cfg["serve"]["socket"], server.handle).open()
        except (ConfigError, LockHeld) as exc:
            print(f"epneu-run: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        return _serve(server, control, stop, HalError, Notifier)
    finally:
        if control is not None:
            control.close()
        for lock in locks:
            lock.release()


def _serve(server, control, stop, HalError, Notifier) -> int:
    cfg = server.cfg
    notifier = server.notifier = Notifier(unset_environment=True)   # before any child process
    # the prediction's worker: spawned now, before the loop thread asks for SCHED_FIFO
    server.pool = prediction_pool()
    try:
        server.pool.submit(warm).result(timeout=120)
        backend = server.backend = build_backend(cfg)
        try:
            backend.open()
            backend.safe_state()
        except HalError as exc:
            print(f"epneu-run: cannot open the bench ({cfg['hal']['backend']}): {exc}", file=sys.stderr)
            return EXIT_ERROR
        stop.attach(server)
        try:
            if stop.requested:
                return EXIT_OK
            if session.live_enabled(cfg):   # the bench safe first; before the loop thread asks for SCHED_FIFO
                server.live = LiveBridge.start(cfg, control.path)
            from .. import _build

            log.info("%s", _build.summary())
            if cfg["loop"]["cpu"] is not None:
                try:
                    os.sched_setaffinity(0, {cfg["loop"]["cpu"]})
                except (OSError, AttributeError):
                    pass
            first = server.new_idle()
            rt = Runtime(server.idle_cfg, backend, notifier=notifier, segment=first)
            with server._lock:
                server.runtime = rt
                if server._shutdown:        # a stop signal before the loop existed
                    rt.request_stop(server._shutdown)
            sys.setswitchinterval(0.0005)   # a request thread holds the GIL at most 0.5 ms at a time
            gc.collect()
            gc.freeze()                     # run() disables the collector; each experiment's end collects
            threading.Thread(target=_when_up, args=(rt, first, control), name="when-up", daemon=True).start()
            notifier.ready(status="idle")
            log.info("serving on %s (pid %d): idle, outputs at %g V", control.path, os.getpid(),
                     cfg["safety"]["safe_voltage"])
            # the one loop, for the daemon's life: the main thread's (a stop signal's handler runs
            # in it, once a cycle); it applies the real-time set-up and syncs with the bench
            rt.run(until_stopped=True, other_threads=True)
        finally:
            notifier.stopping()
            for th in server._finishers:
                th.join(30.0)
            gc.enable()
            try:
                backend.close()
            except HalError as exc:
                log.error("closing the bench: %s", exc)
        tr = server._transitions()
        cycles = server.runtime.total_cycles()
        log.info("shut down (%s): %d cycles, %d transitions, max %s cycles missed in one", server._shutdown,
                 cycles, tr["count"], tr["max_missed_cycles"])
        print(f"epneu-run --serve: stopped ({server._shutdown}): {cycles} cycles, "
              f"{tr['count']} transitions (max {tr['max_missed_cycles']} cycles missed)", flush=True)
        return EXIT_OK
    finally:
        server.pool.shutdown(wait=False, cancel_futures=True)
        if server.live is not None:
            server.live.close()


def _when_up(rt, first, control):
    """Once the loop runs (its real-time set-up applied): the control socket's threads take
    SCHED_FIFO 1 where the loop has FIFO, so that a thread holding the GIL is not preempted by
    ordinary processes while the loop waits for it."""
    while not first.started.wait(0.5):
        if first.ended.is_set():
            return
    if "sched_fifo" in rt.rt.granted:
        control.priority = 1

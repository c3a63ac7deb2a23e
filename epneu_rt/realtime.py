"""Real-time set-up of a process: SCHED_FIFO, locked memory, CPU affinity.

One helper for the 1 kHz loop and the MCAP writer process alike. Each request is tried;
what the kernel grants is remembered (``granted``), what it refuses is a warning, never an
error: a loop that cannot get real-time scheduling still runs, and says so (ros2_control
does the same).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger("epneu_rt.realtime")

MCL_CURRENT, MCL_FUTURE = 1, 2


class RealtimeSetup:
    """Ask for SCHED_FIFO ``priority`` (0 = do not ask), ``lock_memory`` (mlockall) and a
    set of ``cpus`` (None = leave as is); remember what was granted."""

    def __init__(self, priority: int = 0, lock_memory: bool = False, cpus=None):
        self.priority = int(priority)
        self.lock_memory = bool(lock_memory)
        self.cpus = None if cpus is None else ({cpus} if isinstance(cpus, int) else set(cpus))
        self.granted: dict = {}
        self.warnings: list[str] = []

    @classmethod
    def from_loop_section(cls, loop: dict) -> "RealtimeSetup":
        return cls(loop["priority"], loop["lock_memory"], loop["cpu"])

    def apply(self) -> None:
        if self.priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self.granted["sched_fifo"] = self.priority
            except (OSError, AttributeError) as exc:
                self._warn(f"SCHED_FIFO priority {self.priority} not granted ({exc}); running SCHED_OTHER")
        if self.lock_memory:
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
                if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
                self.granted["mlockall"] = True
            except (OSError, AttributeError) as exc:
                self._warn(f"mlockall not granted ({exc}); page faults may add latency")
        if self.cpus is not None:
            try:
                os.sched_setaffinity(0, self.cpus)
                self.granted["cpu"] = min(self.cpus) if len(self.cpus) == 1 else sorted(self.cpus)
            except (OSError, AttributeError) as exc:
                self._warn(f"CPU affinity {sorted(self.cpus)} not granted ({exc})")

    def undo(self) -> None:
        if "sched_fifo" in self.granted:
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass

    def _warn(self, text):
        self.warnings.append(text)
        log.warning(text)

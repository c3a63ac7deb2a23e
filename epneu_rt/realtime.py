"""Real-time set-up of a process: SCHED_FIFO, locked memory, CPU affinity, and a PM QoS
request that keeps the CPUs out of deep idle states.

The last one is where most of a sleeping loop's wake-up latency went on the project's
machine: cyclictest holds ``/dev/cpu_dma_latency`` at 0 while it runs (its ``--laptop``
option does not), and without it cyclictest itself wakes as late as the loop did (p50
40 vs 18 us, p99 121 vs 48 us; docs/benchmarks.md). The loop asks for the same while it runs
SCHED_FIFO; the request lasts as long as the file stays open, and costs power on a laptop.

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
import struct

log = logging.getLogger("epneu_rt.realtime")

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
PM_QOS_PATH = "/dev/cpu_dma_latency"


class RealtimeSetup:
    """Ask for SCHED_FIFO ``priority`` (0 = do not ask), ``lock_memory`` (mlockall) and a
    set of ``cpus`` (None = leave as is); remember what was granted."""

    def __init__(self, priority: int = 0, lock_memory: bool = False, cpus=None, idle_latency_us=None):
        self.priority = int(priority)
        self.lock_memory = bool(lock_memory)
        self.idle_latency_us = None if idle_latency_us is None else int(idle_latency_us)
        self._pm_qos = None
        self.cpus = None if cpus is None else ({cpus} if isinstance(cpus, int) else set(cpus))
        self.granted: dict = {}
        self.warnings: list[str] = []

    @classmethod
    def from_loop_section(cls, loop) -> "RealtimeSetup":
        """The loop's set-up: with SCHED_FIFO asked for, also the CPUs' idle-state latency
        held at 0 (as cyclictest does)."""
        return cls(loop["priority"], loop["lock_memory"], loop["cpu"],
                   idle_latency_us=0 if loop["priority"] > 0 else None)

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
                if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
                    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
                self.granted["mlockall"] = True
            except (OSError, AttributeError) as exc:
                self._warn(f"mlockall not granted ({exc}); page faults may add latency")
        if self.idle_latency_us is not None:
            self._hold_idle_latency()
        if self.cpus is not None:
            try:
                os.sched_setaffinity(0, self.cpus)
                self.granted["cpu"] = min(self.cpus) if len(self.cpus) == 1 else sorted(self.cpus)
            except (OSError, AttributeError) as exc:
                self._warn(f"CPU affinity {sorted(self.cpus)} not granted ({exc})")

    def _hold_idle_latency(self) -> None:
        try:
            fh = open(PM_QOS_PATH, "wb", buffering=0)
            fh.write(struct.pack("i", self.idle_latency_us))
        except OSError as exc:
            self._warn(f"CPU idle-state latency request ({PM_QOS_PATH}) not granted ({exc}); "
                       "wake-ups may be tens of microseconds later")
            return
        self._pm_qos = fh
        self.granted["cpu_dma_latency_us"] = self.idle_latency_us

    def undo(self) -> None:
        if self._pm_qos is not None:
            self._pm_qos.close()          # ends the request
            self._pm_qos = None
        if "sched_fifo" in self.granted:
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass

    def _warn(self, text):
        self.warnings.append(text)
        log.warning(text)

"""Closed-loop simulation: the daemon's own :class:`~epneu_rt.runtime.loop.Runtime` on the
sim backend in simulated time, its rows kept in memory.

The same code path as ``epneu-run --fast`` (same backend, world, controller, loop body),
without the supervisor (a study wants to see a divergence, not a safe stop) and without a
log file: :class:`MemoryRecorder` keeps each cycle's row with the plant's true pressures
and external force beside it.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from .assemble import build_backend, build_controller
from .record.fields import FIELD_INDEX
from .runtime import metrics
from .runtime.loop import Runtime

COLUMNS = ("t", "y_true", "y", "y_ref", "sigma_true", "sigma", "sigma_dot", "sigma_ddot",
           "u", "u_n", "u_d", "delta_hat", "p_P", "p_N", "force", "a_true")
_FROM_ROW = [FIELD_INDEX[n] for n in ("t", "y_true", "y", "y_ref", "sigma", "sigma_dot", "sigma_ddot",
                                      "u", "u_n", "u_d", "delta_hat")]


@dataclass
class SimResult:
    data: np.ndarray                 # (n, len(COLUMNS))
    design: dict
    tracking: dict
    control: dict
    diverged: bool
    faults: list = field(default_factory=list)
    columns: tuple = field(default=COLUMNS)

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


class MemoryRecorder:
    """A recorder for in-process runs: the cycle rows as a list, with the simulated plant's
    true chamber pressures, external force and acceleration at the row's time (the loop
    records before the world advances, so the plant is at t)."""

    def __init__(self, plant):
        self.plant = plant
        self.rows: list = []
        self.faults: list = []

    def record(self, row) -> None:
        p = self.plant
        self.rows.append((row, p.p_P, p.p_N, p.force_now(), p.acceleration()))

    def record_fault(self, t, kind, detail) -> None:
        self.faults.append((t, kind, detail))

    def table(self) -> np.ndarray:
        out = np.empty((len(self.rows), len(COLUMNS)))
        for i, (row, pP, pN, F, a) in enumerate(self.rows):
            t, y_true, y, y_ref, s, sd, sdd, u, un, ud, dh = (row[j] for j in _FROM_ROW)
            out[i] = (t, y_true, y, y_ref, y_true - y_ref, s, sd, sdd, u, un, ud, dh, pP, pN, F, a)
        return out


def simulate(cfg: dict, duration: float | None = None, initial: tuple | None = None,
             controller=None) -> SimResult:
    """Run the configured controller against the configured world for ``duration`` s.

    ``initial``: optional plant state (y, v, p_P, p_N); default rest at y = 0 with both
    pressures at the u = 0 equilibrium. ``controller``: a controller object to use instead
    of the configured one (studies that swap an estimator).
    """
    c = copy.deepcopy(dict(cfg))
    c["loop"] = dict(c["loop"], mode="fast", duration=cfg["loop"]["duration"] if duration is None else duration)
    c["safety"] = dict(c["safety"], enabled=False)
    c["hal"] = dict(c["hal"], backend="sim")
    backend = build_backend(c)
    world = backend.world
    if initial is not None:
        world.initial = tuple(initial)
    ctl = build_controller(c) if controller is None else controller
    rec = MemoryRecorder(world.plant)
    runtime = Runtime(c, backend, ctl, recorder=rec)
    design = runtime.arm()
    try:
        runtime.run()
    finally:
        backend.close()
    data = rec.table()
    t, sig = data[:, 0], data[:, COLUMNS.index("sigma_true")]
    n = int(round(c["loop"]["duration"] * c["loop"]["rate_hz"]))
    return SimResult(data, design, metrics.tracking(t, sig, ctl.tf),
                     metrics.control(data[:, COLUMNS.index("u")], ctl.u_max),
                     metrics.diverged(sig) or len(data) < n, faults=rec.faults)

"""Closed-loop simulation: controller + plant model, zero-order hold, simulated time.

Pure: no I/O, no wall clock. The runtime's fast mode runs the same objects in
the same order (read -> control -> write -> plant advances one period), so
both give the same numbers for the same configuration.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .control.controller import build_controller
from .runtime import metrics
from .sim.sensors import SensorModel
from .sim.world import plant_from_config

COLUMNS = ("t", "y_true", "y", "y_ref", "sigma_true", "sigma", "sigma_dot", "sigma_ddot",
           "u", "u_n", "u_d", "delta_hat", "p_P", "p_N", "force")


@dataclass
class SimResult:
    data: np.ndarray                 # (n, len(COLUMNS))
    design: dict
    tracking: dict
    control: dict
    diverged: bool
    columns: tuple = field(default=COLUMNS)

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


def simulate(cfg: dict, duration: float | None = None, initial: tuple | None = None) -> SimResult:
    """Run the configured controller against the configured plant for ``duration`` s.

    ``initial``: optional plant state (y, v, p_P, p_N); default rest at y = 0
    with both pressures at the u = 0 equilibrium.
    """
    duration = cfg["loop"]["duration"] if duration is None else duration
    period = 1.0 / cfg["loop"]["rate_hz"]
    n = int(round(duration / period))
    plant = plant_from_config(cfg)
    if initial is not None:
        plant.reset(*initial)
    sensors = SensorModel(cfg["sensors"])
    ctl = build_controller(cfg)
    m = sensors.sample(plant, 0)
    design = ctl.arm(0.0, m)
    out = np.empty((n, len(COLUMNS)))
    F = plant.disturbance.force
    for k in range(n):
        t = k * period
        m = sensors.sample(plant, k)
        u = ctl.step(t, m)
        out[k] = (t, plant.y, m.position, ctl.y_ref, plant.y - ctl.y_ref, ctl.sigma, ctl.sigma_dot,
                  ctl.sigma_ddot, u, ctl.u_n, ctl.u_d, ctl.delta_hat, plant.p_P, plant.p_N, F(t))
        plant.advance(period, u)
        if not (abs(plant.y) < 1.0 and abs(plant.v) < 100.0):  # numerically gone; stop early
            out = out[: k + 1]
            break
    t, sig = out[:, 0], out[:, COLUMNS.index("sigma_true")]
    return SimResult(out, design, metrics.tracking(t, sig, ctl.tf),
                     metrics.control(out[:, COLUMNS.index("u")], ctl.u_max),
                     metrics.diverged(sig) or len(out) < n)

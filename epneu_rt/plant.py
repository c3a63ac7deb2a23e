"""The simulated world: plant integration, external force, sensors.

Used by the ``sim`` HAL backend and by :func:`epneu_rt.simulate.simulate`, so
that both produce the same numbers for the same configuration.

Integrator: classical RK4 on eq. (1) with ``sim.substeps`` equal sub-steps per
loop period, zero-order hold on u and the external force evaluated at each
RK stage. The mechanical mode of the bench (pneumatic spring, about 145 rad/s)
is the fastest dynamics; at 1 ms / 4 sub-steps omega*h = 0.036 and RK4's
error is far below the 1 um position quantum (tests/test_plant.py measures it
against 64 sub-steps). Hard end stops at +-plant.stroke: position clamped,
velocity into the stop zeroed.
"""
from __future__ import annotations

import math
import random

from hal.base import Measurement

from .model import BenchModel, BenchParams


class Disturbance:
    """Sum of external-force terms F_ext(t) (N) and their rate (N/s).

    Kinds: ``sine`` (amplitude, omega, phase), ``step`` (amplitude, at; the
    rate's impulse at the step is not represented), ``constant`` (amplitude).
    """

    def __init__(self, terms: list[dict]):
        self.sines = [(t["amplitude"], t["omega"], t["phase"]) for t in terms if t["kind"] == "sine"]
        self.steps = [(t["amplitude"], t["at"]) for t in terms if t["kind"] == "step"]
        self.const = sum(t["amplitude"] for t in terms if t["kind"] == "constant")

    def force(self, t: float) -> float:
        f = self.const
        for a, w, ph in self.sines:
            f += a * math.sin(w * t + ph)
        for a, at in self.steps:
            if t >= at:
                f += a
        return f

    def rate(self, t: float) -> float:
        r = 0.0
        for a, w, ph in self.sines:
            r += a * w * math.cos(w * t + ph)
        return r


class Plant:
    """Eq. (1) integrated in simulated time. State: y, v, p_P, p_N at time t."""

    def __init__(self, params: BenchParams, disturbance: Disturbance, substeps: int = 4):
        self.model = BenchModel(params)
        self.disturbance = disturbance
        self.substeps = int(substeps)
        self.stroke = params.stroke
        self.reset()

    def reset(self, y: float = 0.0, v: float = 0.0, p_P: float | None = None, p_N: float | None = None) -> None:
        """Default: y = 0, v = 0, both pressures at the u = 0 equilibrium of phi."""
        p_eq = self.model.equilibrium_pressure() if p_P is None or p_N is None else None
        self.t = 0.0
        self.y, self.v = float(y), float(v)
        self.p_P = float(p_P) if p_P is not None else p_eq
        self.p_N = float(p_N) if p_N is not None else p_eq
        self.at_stop = False

    def acceleration(self) -> float:
        return self.model.acceleration(self.v, self.p_P, self.p_N, self.disturbance.force(self.t))

    def advance(self, duration: float, u: float) -> None:
        """Integrate over ``duration`` seconds with u held constant (ZOH)."""
        if duration <= 0.0:
            return
        n = self.substeps
        h = duration / n
        f = self.model.derivatives
        F = self.disturbance.force
        y, v, pP, pN, t = self.y, self.v, self.p_P, self.p_N, self.t
        stroke = self.stroke
        for _ in range(n):
            Fa = F(t)
            Fm = F(t + 0.5 * h)
            Fb = F(t + h)
            k1 = f(y, v, pP, pN, u, Fa)
            k2 = f(y + 0.5 * h * k1[0], v + 0.5 * h * k1[1], pP + 0.5 * h * k1[2], pN + 0.5 * h * k1[3], u, Fm)
            k3 = f(y + 0.5 * h * k2[0], v + 0.5 * h * k2[1], pP + 0.5 * h * k2[2], pN + 0.5 * h * k2[3], u, Fm)
            k4 = f(y + h * k3[0], v + h * k3[1], pP + h * k3[2], pN + h * k3[3], u, Fb)
            h6 = h / 6.0
            y += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            v += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            pP += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            pN += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            t += h
            if y > stroke:
                y, v = stroke, min(v, 0.0)
                self.at_stop = True
            elif y < -stroke:
                y, v = -stroke, max(v, 0.0)
                self.at_stop = True
        self.y, self.v, self.p_P, self.p_N, self.t = y, v, pP, pN, t


class SensorModel:
    """Sensors of the bench, seen by the controller.

    ``ideal``: exact y, v and acceleration, exact pressures. Otherwise the
    bench's sensors: position quantised to ``position_resolution`` (m),
    pressures with Gaussian noise of ``pressure_noise`` Pa standard deviation
    (seeded), no velocity or acceleration.
    """

    def __init__(self, section: dict):
        self.ideal = bool(section["ideal"])
        self.res = float(section["position_resolution"])
        self.noise = float(section["pressure_noise"])
        self.rng = random.Random(section["seed"])

    def sample(self, plant: Plant, seq: int) -> Measurement:
        y = plant.y
        if self.ideal:
            return Measurement(plant.t, seq, y, plant.p_P, plant.p_N, plant.v, plant.acceleration(), y)
        res = self.res
        yq = round(y / res) * res if res > 0.0 else y
        g = self.rng.gauss
        s = self.noise
        pP = plant.p_P + g(0.0, s) if s > 0.0 else plant.p_P
        pN = plant.p_N + g(0.0, s) if s > 0.0 else plant.p_N
        return Measurement(plant.t, seq, yq, pP, pN, math.nan, math.nan, y)


def plant_from_config(cfg: dict) -> Plant:
    return Plant(BenchParams.from_config(cfg["plant"]), Disturbance(cfg["disturbance"]), cfg["sim"]["substeps"])

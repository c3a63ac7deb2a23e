# cython: annotation_typing=False
# (Cython: the annotations below are documentation; a configuration is a Mapping, not a dict)
"""The simulated bench: plant, external force and sensors, behind the protocol the ``sim``
HAL backend takes (:class:`hal.sim.World`).

:func:`world_from_config` builds it from a validated configuration's sections (``plant``,
``disturbance``, ``sensors``, ``sim``); the bench emulator and the closed-loop simulation
use the same world, so all three give the same numbers for the same configuration.
"""
from __future__ import annotations

from hal.sim import WorldBase

from ..control.model import BenchParams
from .delay import DelayedWorld
from .effects import PlantEffects, delay_cycles
from .faults import FaultyWorld
from .plant import Disturbance, Plant, TwinPlant
from .sensors import SensorModel


class SimWorld(WorldBase):
    """Plant + sensors. ``sample_ahead``: the sample for the next cycle may be taken as soon
    as the plant has been integrated (the sensors draw their noise in sample order)."""

    sample_ahead = True

    def __init__(self, plant: Plant, sensors: dict, initial: tuple | None = None):
        self.plant = plant
        self.initial = initial          # (y, v, p_P, p_N) at reset; None = at rest, equilibrium
        self.sensors_section = sensors
        self.sensors = SensorModel(sensors)

    @property
    def t(self) -> float:
        return self.plant.t

    def now(self) -> float:
        return self.plant.t

    def advance(self, duration: float, u: float) -> None:
        self.plant.advance(duration, u)

    def reset(self) -> None:
        if self.initial is None:
            self.plant.reset()
        else:
            self.plant.reset(*self.initial)
        self.sensors = SensorModel(self.sensors_section)

    def sample(self, seq):
        return self.sensors.sample(self.plant, seq)

    def stats(self) -> dict:
        return {"end_stop_hit": self.plant.at_stop}


def plant_from_config(cfg: dict) -> Plant:
    """The configured plant: today's :class:`Plant` when every effect of the twin is at its
    off value and the start is the same (the fast path, bit for bit the idealised plant; see
    :meth:`PlantEffects.fast_path`), else :class:`TwinPlant`."""
    params = BenchParams.from_config(cfg["plant"])
    dist = Disturbance(cfg["disturbance"])
    fx = PlantEffects.from_config(cfg)
    if fx.fast_path(dist.force(0.0)):
        return Plant(params, dist, cfg["sim"]["substeps"])
    return TwinPlant(params, dist, cfg["sim"]["substeps"], fx)


def world_from_config(cfg: dict):
    """The configured world: :class:`SimWorld`, wrapped in :class:`FaultyWorld` when
    ``sim.faults`` is not empty, and that in :class:`DelayedWorld` when ``sim.delay_cycles``
    is not zero (the link's delay sits between the bench, faults included, and the loop)."""
    world = SimWorld(plant_from_config(cfg), cfg["sensors"])
    faults = cfg["sim"]["faults"]
    if cfg["loop"]["mode"] == "fast":   # a stall in simulated time is the loop clock's (SimClock)
        faults = [f for f in faults if f["kind"] != "stall"]
    if faults:
        world = FaultyWorld(world, faults)
    d_cmd, d_meas = delay_cycles(cfg)
    if d_cmd or d_meas:
        world = DelayedWorld(world, 1.0 / cfg["loop"]["rate_hz"], d_cmd, d_meas)
    return world

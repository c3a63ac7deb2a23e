# cython: annotation_typing=False
# (Cython: the annotations below are documentation; a configuration is a Mapping, not a dict)
"""The simulated bench: plant, external force and sensors, behind the protocol the ``sim``
HAL backend takes (:class:`hal.sim.World`).

:func:`world_from_config` builds it from a validated configuration's sections (``plant``,
``disturbance``, ``sensors``, ``sim``); the bench emulator and the closed-loop simulation
use the same world, so all three give the same numbers for the same configuration.
"""
from __future__ import annotations

import math
from dataclasses import replace

from hal.sim import WorldBase

from ..control.model import BenchParams
from .delay import DelayedWorld
from .effects import PlantEffects, delay_cycles
from .faults import FaultyWorld
from .load import load_from_section
from .plant import Disturbance, Plant, TwinPlant
from .sensors import SensorModel

_NAN = math.nan


class SimWorld(WorldBase):
    """Plant + sensors (+ the perturbation actuator). ``sample_ahead``: the sample for the next
    cycle may be taken as soon as the plant has been integrated (the sensors draw their noise
    in sample order).

    ``load``: None, the plant's own ``disturbance`` is F_ext exactly (the idealised world); or
    a model of the perturbation actuator (epneu_rt/sim/load.py) whose force the plant gets as
    one ramp per period. Its reference is the one commanded through the HAL
    (:meth:`command_load`, ``load.enabled``: the daemon drives the load) or, with
    ``schedule`` (a :class:`Disturbance`), the disturbance section at the world's time (the
    load driven by someone else, from the world's t = 0)."""

    sample_ahead = True

    def __init__(self, plant: Plant, sensors: dict, initial: tuple | None = None, load=None,
                 schedule: Disturbance | None = None):
        self.plant = plant
        self.initial = initial          # (y, v, p_P, p_N) at reset; None = at rest, equilibrium
        self.sensors_section = sensors
        self.sensors = SensorModel(sensors)
        self.load = load
        self.schedule = schedule        # None: the load's reference is commanded (command_load)
        self.load_ref = 0.0             # the commanded reference held, N

    def command_load(self, force):
        self.load_ref = force

    def load_reference(self) -> float:
        """The load's reference now, N (commanded, or the schedule at the world's time)."""
        if self.schedule is not None:
            return self.schedule.force(self.plant.t)
        return self.load_ref

    @property
    def t(self) -> float:
        return self.plant.t

    def now(self) -> float:
        return self.plant.t

    def advance(self, duration: float, u: float) -> None:
        load = self.load
        plant = self.plant
        if load is not None and duration > 0.0:
            t0 = plant.t
            f0 = load.force
            f1 = load.step(duration, self.load_reference(), plant.v)
            plant.disturbance.set_ramp(t0, duration, f0, f1)
            plant._F_t = _NAN          # the plant's cached F_ext belongs to the last ramp
        plant.advance(duration, u)

    def reset(self) -> None:
        if self.load is not None:
            # the load starts on its reference (0 N when commanded: the daemon is still safe)
            self.load_ref = 0.0
            f0 = self.schedule.force(0.0) if self.schedule is not None else 0.0
            self.load.reset(f0)
            self.plant.disturbance.set_ramp(0.0, 1.0, f0, f0)
            self.plant._F_t = math.nan
        if self.initial is None:
            self.plant.reset()
        else:
            self.plant.reset(*self.initial)
        self.sensors = SensorModel(self.sensors_section)

    def sample(self, seq):
        m = self.sensors.sample(self.plant, seq)
        # the force on the carriage now (a load cell's reading: exact, or with
        # sensors.load_force_noise)
        load = self.load
        m.load_force = self.sensors.load_reading(load.force if load is not None else self.plant.force_now())
        return m

    def stats(self) -> dict:
        return {"end_stop_hit": self.plant.at_stop}


def load_modelled(cfg) -> bool:
    """The world models the perturbation actuator (else the plant's F_ext is the disturbance
    section exactly): ``plant.load_actuator.kind`` is not ``ideal``, or the daemon commands
    the load (``load.enabled``: the force is then its reference, held over each period)."""
    return cfg["plant"]["load_actuator"]["kind"] != "ideal" or bool(cfg["load"]["enabled"])


def plant_from_config(cfg: dict) -> Plant:
    """The configured plant: today's :class:`Plant` when every effect of the twin is at its
    off value and the start is the same (the fast path, bit for bit the idealised plant; see
    :meth:`PlantEffects.fast_path`), else :class:`TwinPlant`. With the load modelled
    (:func:`load_modelled`) the plant's force is the load model's (a ramp per period, set by
    :class:`SimWorld`), and a ``pid_cylinder`` adds its rod's mass and seal friction."""
    plant_section = cfg["plant"]
    la = plant_section["load_actuator"]
    fx = PlantEffects.from_config(cfg)
    if load_modelled(cfg):
        dist = Disturbance(())
        dist.set_ramp(0.0, 1.0, 0.0, 0.0)
        if la["kind"] == "pid_cylinder":
            plant_section = {**plant_section, "mass": float(plant_section["mass"]) + float(la["rod_mass"])}
            seal = float(la["seal_friction"])
            fx = replace(fx, coulomb_friction=fx.coulomb_friction + seal,
                         static_friction=max(fx.static_friction, fx.coulomb_friction) + seal)
    else:
        dist = Disturbance(cfg["disturbance"])
    params = BenchParams.from_config(plant_section)
    if fx.fast_path(dist.force(0.0)):
        return Plant(params, dist, cfg["sim"]["substeps"])
    return TwinPlant(params, dist, cfg["sim"]["substeps"], fx)


def world_from_config(cfg: dict):
    """The configured world: :class:`SimWorld`, wrapped in :class:`FaultyWorld` when
    ``sim.faults`` is not empty, and that in :class:`DelayedWorld` when ``sim.delay_cycles``
    is not zero (the link's delay sits between the bench, faults included, and the loop)."""
    load = schedule = None
    if load_modelled(cfg):
        load = load_from_section(cfg["plant"]["load_actuator"], cfg["sim"]["substeps"])
        if not cfg["load"]["enabled"]:
            schedule = Disturbance(cfg["disturbance"])
    world = SimWorld(plant_from_config(cfg), cfg["sensors"], load=load, schedule=schedule)
    faults = cfg["sim"]["faults"]
    if cfg["loop"]["mode"] == "fast":   # a stall in simulated time is the loop clock's (SimClock)
        faults = [f for f in faults if f["kind"] != "stall"]
    if faults:
        world = FaultyWorld(world, faults)
    d_cmd, d_meas = delay_cycles(cfg)
    if d_cmd or d_meas:
        world = DelayedWorld(world, 1.0 / cfg["loop"]["rate_hz"], d_cmd, d_meas)
    return world

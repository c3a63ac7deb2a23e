"""The bench twin's effects, read from the configuration (plant, valve, start, link delay).

These parameters belong to the simulated world only: the controller's model
(:class:`epneu_rt.control.model.BenchParams`) never sees them. Keys (docs/bench_twin.md):

=================================  ==========================================================  ===========
key                                effect                                                      off value
=================================  ==========================================================  ===========
plant.coulomb_friction             Coulomb friction, N                                         0
plant.static_friction              breakaway force (Stribeck peak), N; <= Coulomb: no peak     0
plant.stribeck_velocity            Stribeck decay velocity, m/s                                (0.01)
plant.valve.bandwidth_hz           natural frequency of the 2nd-order spool, Hz; 0 = ideal     0
plant.valve.damping                its damping ratio                                           (0.7)
plant.valve.dead_zone              symmetric dead band on the spool position, V                0
plant.valve.offset                 null offset added to the command, V                         0
plant.valve.flow_scale             multiplies the psi * u term (volts to flow)                 1.0
plant.start                        ``unbalanced`` (equal pressures) or ``equilibrium``         unbalanced
sim.delay_cycles.command           loop periods between a command and the valves acting on it  0
sim.delay_cycles.measurement       loop periods between a sample and the controller seeing it  0
sensors.position_offset            added to the position reading, m                            0
sensors.pressure_offset            added to both pressure readings, Pa                         0
=================================  ==========================================================  ===========
"""
from __future__ import annotations

from dataclasses import dataclass

START_KINDS = ("unbalanced", "equilibrium")


@dataclass(frozen=True)
class PlantEffects:
    coulomb_friction: float = 0.0
    static_friction: float = 0.0
    stribeck_velocity: float = 0.01
    valve_bandwidth_hz: float = 0.0
    valve_damping: float = 0.7
    valve_dead_zone: float = 0.0
    valve_offset: float = 0.0
    flow_scale: float = 1.0
    start: str = "unbalanced"

    @classmethod
    def from_config(cls, cfg) -> "PlantEffects":
        p = cfg["plant"]
        v = p["valve"]
        fx = cls(float(p["coulomb_friction"]), float(p["static_friction"]), float(p["stribeck_velocity"]),
                 float(v["bandwidth_hz"]), float(v["damping"]), float(v["dead_zone"]), float(v["offset"]),
                 float(v["flow_scale"]), str(p["start"]))
        if fx.start not in START_KINDS:
            raise ValueError(f"plant.start: expected one of {', '.join(START_KINDS)}, got {fx.start!r}")
        if fx.stribeck_velocity <= 0.0 and fx.static_friction > fx.coulomb_friction:
            raise ValueError("plant.stribeck_velocity must be > 0 with a Stribeck peak")
        return fx

    @property
    def off(self) -> bool:
        """Every effect at its off value: the world runs today's :class:`Plant` (fast path)."""
        return (self.coulomb_friction == 0.0 and self.static_friction == 0.0 and self.valve_bandwidth_hz == 0.0
                and self.valve_dead_zone == 0.0 and self.valve_offset == 0.0 and self.flow_scale == 1.0
                and self.start == "unbalanced")


def delay_cycles(cfg) -> tuple[int, int]:
    """(command, measurement) delay in loop periods, from ``sim.delay_cycles``."""
    d = cfg["sim"]["delay_cycles"]
    return int(d["command"]), int(d["measurement"])


OFF_PLANT = {"coulomb_friction": 0.0, "static_friction": 0.0,
             "valve": {"bandwidth_hz": 0.0, "damping": 0.7, "dead_zone": 0.0, "offset": 0.0, "flow_scale": 1.0},
             "start": "unbalanced"}


def idealised(cfg: dict) -> dict:
    """A copy of ``cfg`` with every twin effect off (plant, sensor offsets, link delay): what a
    prediction from the controller's own model (arming) must run, whatever the bench twin is."""
    c = dict(cfg)
    c["plant"] = {**cfg["plant"], **{k: (dict(v) if isinstance(v, dict) else v) for k, v in OFF_PLANT.items()}}
    c["sensors"] = {**cfg["sensors"], "position_offset": 0.0, "pressure_offset": 0.0}
    c["sim"] = {**cfg["sim"], "delay_cycles": {"command": 0, "measurement": 0}}
    return c

"""The bench twin's effects, read from the configuration (plant, valve, start, link delay).

These parameters belong to the simulated world only: the controller's model
(:class:`epneu_rt.control.model.BenchParams`) never sees them. Keys (docs/bench_twin.md):

=================================  ==========================================================  ===========
key                                effect                                                      off value
=================================  ==========================================================  ===========
plant.coulomb_friction             Coulomb friction, N                                         0
plant.static_friction              breakaway force (Stribeck peak), N; <= Coulomb: no peak     0
plant.stribeck_velocity            Stribeck decay velocity, m/s                                (any)
plant.valve.bandwidth_hz           natural frequency of the 2nd-order spool, Hz; 0 = ideal     0
plant.valve.damping                its damping ratio                                           (any)
plant.valve.dead_zone              symmetric dead band on the spool position, V                0
plant.valve.offset                 null offset added to the command, V                         0
plant.valve.flow_scale             multiplies the psi * u term (volts to flow)                 1.0
plant.start                        ``equilibrium`` (at rest under F_ext(0)) or ``unbalanced``  (see below)
sim.delay_cycles.command           loop periods between a command and the valves acting on it  0
sim.delay_cycles.measurement       loop periods between a sample and the controller seeing it  0
sensors.position_offset            added to the position reading, m                            0
sensors.pressure_offset            added to both pressure readings, Pa                         0
=================================  ==========================================================  ===========

``plant.start`` is not an effect with an off value: ``equilibrium`` (the default) starts at rest
with pressures that balance F_ext(0); ``unbalanced`` starts with both pressures at the u = 0
equilibrium of phi whatever the load (the plant before issue 12). Without a load at t = 0 the two
are the same start, so the fast path (today's :class:`Plant`) runs either.
"""
from __future__ import annotations

from dataclasses import dataclass

START_KINDS = ("unbalanced", "equilibrium")


@dataclass(frozen=True)
class PlantEffects:
    """The effects' values, every one given (:meth:`from_config`: the schema's, defaults there)."""
    coulomb_friction: float
    static_friction: float
    stribeck_velocity: float
    valve_bandwidth_hz: float
    valve_damping: float
    valve_dead_zone: float
    valve_offset: float
    flow_scale: float
    start: str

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
        """Every effect at its off value (the start aside: :meth:`fast_path` decides that)."""
        return (self.coulomb_friction == 0.0 and self.static_friction == 0.0 and self.valve_bandwidth_hz == 0.0
                and self.valve_dead_zone == 0.0 and self.valve_offset == 0.0 and self.flow_scale == 1.0)

    def fast_path(self, load_at_start: float) -> bool:
        """Today's :class:`Plant` is this plant: every effect off, and the start is its start
        (``unbalanced``, or ``equilibrium`` with no load at t = 0: equal pressures either way)."""
        return self.off and (self.start == "unbalanced" or load_at_start == 0.0)


def delay_cycles(cfg) -> tuple[int, int]:
    """(command, measurement) delay in loop periods, from ``sim.delay_cycles``."""
    d = cfg["sim"]["delay_cycles"]
    return int(d["command"]), int(d["measurement"])


OFF_PLANT = {"coulomb_friction": 0.0, "static_friction": 0.0,
             "valve": {"bandwidth_hz": 0.0, "damping": 0.7, "dead_zone": 0.0, "offset": 0.0, "flow_scale": 1.0},
             "start": "unbalanced", "load_actuator": {"kind": "ideal"}}


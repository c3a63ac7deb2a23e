"""Typed parameters of the control layer's constructors.

python-control style: a constructor takes the parameters it needs, not the whole
configuration. These are plain frozen dataclasses; ``from_section`` reads the matching
section of a validated configuration (any mapping of its shape: the plain dicts or the
typed ``Config`` of :mod:`epneu_rt.config`, which this layer does not import).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Optional

# N^2/s^3: controller.kalman.q_pneumatic's default, for KalmanEstimator built without it
DEFAULT_Q_PNEUMATIC = 1.0e5


@dataclass(frozen=True)
class ObserverParams:
    """``controller.observer``: the super-twisting disturbance observer, eqs. (8)-(13)."""

    k1: float
    k2: float
    G: tuple = (0.0, 0.0, 1.0)
    rho: Optional[float] = None
    discretisation: str = "implicit"

    @classmethod
    def from_section(cls, o: Mapping) -> "ObserverParams":
        return cls(o["k1"], o["k2"], tuple(o["G"]), o["rho"], o["discretisation"])


@dataclass(frozen=True)
class KalmanParams:
    """``controller.kalman``: noise intensities of :class:`~epneu_rt.control.kalman.KalmanEstimator`."""

    q_force_rate: float
    r_position: float
    r_pressure: float
    q_pneumatic: float = DEFAULT_Q_PNEUMATIC

    @classmethod
    def from_section(cls, k: Mapping) -> "KalmanParams":
        return cls(k["q_force_rate"], k["r_position"], k["r_pressure"],
                   k.get("q_pneumatic", DEFAULT_Q_PNEUMATIC))


@dataclass(frozen=True)
class CompensationParams:
    """``controller.compensation``: the valve's null offset and dead band, the seals' friction
    (calibrated values the controller cancels; all 0 = off). See
    :mod:`epneu_rt.control.compensation`."""

    valve_offset: float = 0.0
    valve_dead_zone: float = 0.0
    coulomb_friction: float = 0.0
    static_friction: float = 0.0
    stribeck_velocity: float = 0.01
    friction_smoothing: float = 1.0e-3
    friction_velocity: str = "nominal"

    @classmethod
    def from_section(cls, c: Optional[Mapping]) -> "CompensationParams":
        if c is None:
            return cls()
        return cls(**{k: c[k] for k in cls.__dataclass_fields__ if k in c})


@dataclass(frozen=True)
class CascadeParams:
    """``controller.cascade``: the force cascade's loops (kind ``force_cascade``,
    :mod:`epneu_rt.control.cascade`)."""

    force_bandwidth_hz: float = 15.0
    position_pole_hz: float = 4.0
    mode_damping: float = 0.3
    force_integral_hz: float = 0.0
    integral_limit: float = 200.0
    air_spring: str = "keep"
    predict_s: float = 0.0
    pressure_ceiling: float = 6.9e5
    stick_velocity: float = 0.0

    @classmethod
    def from_section(cls, c: Optional[Mapping]) -> "CascadeParams":
        if c is None:
            return cls()
        return cls(**{k: c[k] for k in cls.__dataclass_fields__ if k in c})


@dataclass(frozen=True)
class ControllerParams:
    """``controller`` (but ``controller.model``, which is bench parameters: ``BenchParams``)."""

    kind: str
    tf: float
    q: tuple
    tracking_q: Optional[tuple]
    psi_form: str
    estimator: str
    differentiator_L: float
    kalman: KalmanParams
    observer: ObserverParams
    sign_gain: float
    compensation: CompensationParams = CompensationParams()
    cascade: CascadeParams = CascadeParams()

    @classmethod
    def from_section(cls, c: Mapping) -> "ControllerParams":
        tq = c["tracking_q"]
        return cls(kind=c["kind"], tf=c["tf"], q=tuple(c["q"]), tracking_q=tuple(tq) if tq is not None else None,
                   psi_form=c["psi_form"], estimator=c["estimator"], differentiator_L=c["differentiator"]["L"],
                   kalman=KalmanParams.from_section(c["kalman"]), observer=ObserverParams.from_section(c["observer"]),
                   sign_gain=c["sign_gain"], compensation=CompensationParams.from_section(c.get("compensation")),
                   cascade=CascadeParams.from_section(c.get("cascade")))

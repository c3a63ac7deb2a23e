"""Configuration: defaults -> YAML file -> ``--set`` overrides -> validation -> a checked config.

One schema (pydantic v2 models below) holds every key: its default, its bounds, its
choices, which keys may be null, and the checks that involve several keys. A file only
states what differs from the defaults (the embedded default is ``configs/ideal.yaml``'s
content). Validation collects *all* problems: :class:`ConfigError`'s ``str`` is one line
per problem, ``config error: dotted.key: problem`` (list items as ``sim.faults[0].kind``).

Merging rules (:func:`merge`): mappings merge key by key, except "kinded" sections (a
mapping with a ``kind`` key, e.g. ``reference``) which a new value replaces whole when it
names a different kind; lists and scalars replace. ``null`` is allowed only where the
schema says so (``controller.tracking_q``, ``loop.cpu``, ``sim.faults[].value``; an
empty list or mapping may be written as null).

Results. ``typed=True`` (:func:`build`, :func:`load`, :func:`validate`) gives a
:class:`Config`: immutable and typed (``cfg.loop.rate_hz``), and also a read-only mapping
with the same values (``cfg["loop"]["rate_hz"]``, ``.get``, ``.keys``, ``.items``...) so
code that indexes nested dicts - the HAL backends, which import nothing from here - runs
on it unchanged. Its lists are :class:`FrozenList` (a ``list`` that refuses to change),
free-form mappings :class:`FrozenDict`. The default (``typed=False``) is that config as
plain nested dicts (:func:`as_dict`) plus ``_base_dir``: the compiled hot-path modules
(Cython) annotate some constructor arguments ``dict``/``list`` and Cython then accepts
exact dicts and lists only, not a mapping type nor a subclass (``sim.sensors.SensorModel``,
``sim.plant.Disturbance``, ``runtime.supervisor.Supervisor``); once those annotations
accept any mapping, the default can become typed. Either way, to change a value build a
new config: :func:`replace` (re-validated; the result is of the kind given).
"""
from __future__ import annotations

import copy
import ipaddress
import math
import os
import re
import types
import typing
from collections.abc import Mapping
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import (AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, PrivateAttr,
                      ValidationError, ValidationInfo, model_validator)

from hal import locate_dbc

from .errors import ConfigError

# --- bench flow polynomials -------------------------------------------------
# Source: the Siconos tutorials' model of the same Nantes bench
# (siconos-tutorials, examples/control/SMC/electro_pneumatic_nantesPlugin),
# written there as dp/dt = (C/V)[phi_s + psi_s u] - k S v p / V with
# C = 133.641661725 and p in Pa. Eq. (1) writes krT/V [phi + psi u - S p v/(rT)],
# so phi = phi_s * C/(k r T) (mass flow, kg/s; psi in kg/s/V). Highest power first.
SICONOS_C = 133.641661725
_SCALE = SICONOS_C / (1.2 * 287.0 * 293.0)
_PHI_S = [6.95536270702858e-32, -1.54181893025638e-25, 1.21454472133664e-19,
          -4.47823017035973e-14, 6.78962532904015e-9, 8.53342339766871e-5]
_PSI_PLUS_S = [-1.10088063828155e-27, 1.96424682992079e-21, -1.36184599900831e-15,
               4.32959552123787e-10, -6.27567493976828e-5, 14.462054466034]
_PSI_MINUS_S = [6.42465433109007e-28, -1.38377833290208e-21, 1.14855459001783e-15,
                -4.59203872247267e-10, 1.05066798974752e-4, -6.59951125132568]
PHI = [c * _SCALE for c in _PHI_S]
PSI_PLUS = [c * _SCALE for c in _PSI_PLUS_S]
PSI_MINUS = [c * _SCALE for c in _PSI_MINUS_S]


# --- immutable containers ----------------------------------------------------
def _refuse(self, *_a, **_k):
    raise TypeError(f"{type(self).__name__} is read-only: build a new config with config.replace()")


class FrozenList(list):
    """A list that refuses to change (``==`` a list with the same items; JSON-able)."""

    __slots__ = ()
    append = extend = insert = pop = remove = clear = sort = reverse = _refuse
    __setitem__ = __delitem__ = __iadd__ = __imul__ = _refuse

    def __hash__(self):
        return hash(tuple(self))

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return (FrozenList, (list(self),))


class FrozenDict(dict):
    """A dict that refuses to change (free-form mappings such as ``can.bus_options``)."""

    __slots__ = ()
    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = __ior__ = _refuse

    def __hash__(self):
        return hash(tuple(sorted(self.items(), key=repr)))

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return (FrozenDict, (dict(self),))


class _Problems(ValueError):
    """Raised by a model validator: [(key relative to the model, problem), ...]."""

    def __init__(self, problems: list[tuple[str, str]]):
        self.problems = problems
        super().__init__("; ".join(f"{k}: {p}" for k, p in problems))


def _check(problems: list[tuple[str, str]]) -> None:
    if problems:
        raise _Problems(problems)


class _Section(BaseModel):
    """A frozen, typed section that is also a read-only mapping of its keys."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    # --- read-only Mapping protocol ---------------------------------------------------
    def _keys(self) -> list[str]:
        return list(type(self).model_fields)

    def __getitem__(self, key):
        if isinstance(key, str) and key in type(self).model_fields and key in self._keys():
            return getattr(self, key)
        raise KeyError(key)

    def get(self, key, default=None):
        try:
            return self[key]
        except KeyError:
            return default

    def keys(self):
        return self._keys()

    def values(self):
        return [getattr(self, k) for k in self._keys()]

    def items(self):
        return [(k, getattr(self, k)) for k in self._keys()]

    def __iter__(self):
        return iter(self._keys())

    def __contains__(self, key):
        return key in self._keys()

    def __len__(self):
        return len(self._keys())

    def __eq__(self, other):
        if isinstance(other, (_Section, Mapping)):
            return as_dict(self) == as_dict(other)
        return NotImplemented

    def __hash__(self):
        return hash(tuple(self.items()))

    def tolist(self):
        """Plain data (the protocol ``epneu_rt.record.jsonable`` uses for
        numpy values): the MCAP metadata of a section is its plain mapping."""
        return as_dict(self)


Mapping.register(_Section)


# --- field types ---------------------------------------------------------------
def _integral(v):
    """Whole numbers given as floats (2.0) are ints; anything else is left to the int check."""
    if isinstance(v, float) and math.isfinite(v) and v == int(v):
        return int(v)
    return v


def _listish(v):
    if isinstance(v, tuple):
        return list(v)
    return v


def _none_is_empty_list(v):
    return [] if v is None else _listish(v)


def _scalars(v):
    if v is None:
        return {}
    if isinstance(v, Mapping) and not isinstance(v, _Section):
        problems = []
        for k, x in v.items():
            if not isinstance(k, str) or isinstance(x, (dict, list, tuple, Mapping)):
                problems.append((str(k), f"expected a scalar value, got {_show(x)}"))
            elif isinstance(x, float) and not math.isfinite(x):
                problems.append((str(k), f"must be finite, got {x!r}"))
        _check(problems)
        return FrozenDict(v)
    return v


Num = float                                        # finite (allow_inf_nan=False), int accepted
Pos = Annotated[float, Field(gt=0.0)]
NonNeg = Annotated[float, Field(ge=0.0)]
Bool = bool                                        # strict: true/false only
Str = Annotated[str, Field(min_length=1)]


def Int(**bounds):
    return Annotated[int, BeforeValidator(_integral), Field(**bounds)]


def Vec(n: int, item=float):
    return Annotated[list[item], BeforeValidator(_listish), Field(min_length=n, max_length=n),
                     AfterValidator(FrozenList)]


def ListOf(item):
    return Annotated[list[item], BeforeValidator(_none_is_empty_list), AfterValidator(FrozenList)]


def Kinded(*models):
    return Annotated[Union[models], Field(discriminator="kind")]


ScalarMap = Annotated[dict[str, Any], BeforeValidator(_scalars), AfterValidator(FrozenDict)]
Poly = Vec(6)


def _sub(cls):
    return Field(default_factory=cls)


# --- the schema ----------------------------------------------------------------
class HalSection(_Section):
    backend: Literal["sim", "socketcan"] = "sim"


class LoopSection(_Section):
    rate_hz: Annotated[float, Field(ge=100.0, le=20000.0)] = 1000.0   # Hz; the design is discrete at this rate
    mode: Literal["realtime", "fast"] = "realtime"
    duration: Annotated[float, Field(ge=0.0, le=1.0e7)] = 10.0   # s; 0 = until signalled
    trigger: Literal["timer", "sensor_frame"] = "timer"
    trigger_timeout_s: Pos = 0.1           # sensor_frame: no frame for this long -> sensor_stale fault
    overrun_policy: Literal["count", "fault"] = "fault"  # count only: never latch on overruns
    overrun_fault_streak: Int(ge=1) = 10   # consecutive overruns that fault under policy "fault"
    priority: Int(ge=0, le=99) = 80        # SCHED_FIFO priority when permitted; 0 = do not ask
    cpu: Optional[Int(ge=0)] = None        # CPU affinity or null
    lock_memory: Bool = True
    busy_wait_us: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.0  # spin before each deadline

    @model_validator(mode="after")
    def _cross(self):
        if self.busy_wait_us * 1e-6 >= 0.5 / self.rate_hz:
            _check([("busy_wait_us", "must be below half the period (RT throttling stops a "
                     "SCHED_FIFO task that spins most of the time)")])
        return self


class DifferentiatorSection(_Section):
    L: Annotated[float, Field(gt=0.0, le=1.0e6)] = 10.0


class KalmanSection(_Section):
    """See epneu_rt/control/kalman.py and docs/output_feedback.md."""

    q_force_rate: NonNeg = 1.0e6
    r_position: Pos = 1.0e-6
    r_pressure: Pos = 300.0
    q_pneumatic: Pos = 1.0e5


class ObserverSection(_Section):
    k1: Annotated[float, Field(ge=0.0, le=1.0e7)] = 100.0
    k2: Annotated[float, Field(ge=0.0, le=1.0e7)] = 100.0
    G: Vec(3) = Field(default_factory=lambda: FrozenList([0.0, 0.0, 1.0]))
    rho: NonNeg = 40.0                     # declared bound on |G B dDelta/dt| for gain condition (13)
    discretisation: Literal["implicit", "explicit"] = "implicit"


class ModelOverrides(_Section):
    """``controller.model``: overrides of plant parameters for the controller's model.
    Partial: only the keys given are there (``keys()``, ``as_dict``)."""

    mass: Optional[Annotated[float, Field(ge=0.01, le=1000.0)]] = None
    friction: Optional[NonNeg] = None
    area: Optional[Pos] = None
    half_volume: Optional[Pos] = None
    polytropic: Optional[Annotated[float, Field(ge=1.0, le=1.67)]] = None
    gas_constant: Optional[Pos] = None
    temperature: Optional[Pos] = None
    supply_pressure: Optional[Pos] = None
    exhaust_pressure: Optional[Pos] = None
    stroke: Optional[Annotated[float, Field(ge=1.0e-3, le=10.0)]] = None
    phi: Optional[Poly] = None
    psi_plus: Optional[Poly] = None
    psi_minus: Optional[Poly] = None

    @model_validator(mode="before")
    @classmethod
    def _no_nulls(cls, data):
        if isinstance(data, Mapping):
            _check([(str(k), "must not be null (omit the key to keep the plant's value)")
                    for k, v in data.items() if v is None and k in cls.model_fields])
        return data

    def _keys(self) -> list[str]:
        return [k for k in type(self).model_fields if k in self.model_fields_set]


class CompensationSection(_Section):
    """``controller.compensation``: what the controller knows (from a calibration) of the bench's
    valves and seals, and cancels (docs/control.md, "Compensation"). Every default is off."""

    valve_offset: Annotated[float, Field(ge=-1.0, le=1.0)] = 0.0      # V: the command sent is u - valve_offset
    valve_dead_zone: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0    # V: dead band half-width, inverted
    coulomb_friction: Annotated[float, Field(ge=0.0, le=5000.0)] = 0.0  # N: 0 = no friction compensation
    static_friction: Annotated[float, Field(ge=0.0, le=5000.0)] = 0.0   # N: breakaway; <= coulomb: no peak
    stribeck_velocity: Annotated[float, Field(gt=0.0, le=1.0)] = 0.01   # m/s
    friction_smoothing: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0e-3  # m/s: width of the smoothed sign
    friction_velocity: Literal["nominal", "reference", "estimated"] = "nominal"  # whose velocity the friction follows


class CascadeSection(_Section):
    """``controller.cascade``: the loops of kind ``force_cascade`` (docs/control.md, "The force
    cascade"): a position loop over a pressure-difference (force) loop."""

    force_bandwidth_hz: Annotated[float, Field(gt=0.0, le=200.0)] = 15.0    # force loop's k_f / 2 pi
    position_pole_hz: Annotated[float, Field(gt=0.0, le=100.0)] = 4.0       # slow real pole of the loop
    mode_damping: Annotated[float, Field(gt=0.0, le=10.0)] = 0.3            # damping of the air-spring mode
    force_integral_hz: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0      # PI zero of the force loop; 0 = P only
    integral_limit: Annotated[float, Field(ge=0.0, le=5000.0)] = 200.0      # N: clamp of the force integral
    air_spring: Literal["keep", "cancel"] = "keep"                          # the chambers' stiffness
    predict_s: Annotated[float, Field(ge=0.0, le=0.05)] = 0.0               # s: P predicted this far ahead
    pressure_ceiling: Annotated[float, Field(gt=1.0e5, le=2.0e6)] = 6.9e5    # Pa abs: no filling above (safety.p_max 7e5)


class ControllerSection(_Section):
    kind: Literal["ismc", "ism_sign", "force_cascade"] = "ismc"
    tf: Annotated[float, Field(gt=0.0, le=60.0)] = 2.0   # predefined convergence time, s
    q: Vec(3, NonNeg) = Field(default_factory=lambda: FrozenList([1.0, 1.0, 1.0]))  # Riccati weight diag (R = 1)
    # LQ weight diag of the 2-DOF tracking gain, or null
    tracking_q: Optional[Vec(3, NonNeg)] = Field(default_factory=lambda: FrozenList([1.0e6, 1.0e4, 1.0e2]))
    psi_form: Literal["printed", "estimated_acceleration"] = "estimated_acceleration"  # docs/control.md
    estimator: Literal["auto", "exact", "levant", "levant_filtering", "kalman"] = "auto"
    differentiator: DifferentiatorSection = _sub(DifferentiatorSection)
    kalman: KalmanSection = _sub(KalmanSection)
    observer: ObserverSection = _sub(ObserverSection)
    sign_gain: NonNeg = 150.0              # ism_sign: gain of -G sign(s), m/s^3
    model: ModelOverrides = _sub(ModelOverrides)
    compensation: CompensationSection = _sub(CompensationSection)   # epneu-calibrate writes it
    cascade: CascadeSection = _sub(CascadeSection)                  # kind force_cascade's loops


class SineReference(_Section):
    kind: Literal["sine"] = "sine"
    amplitude: Num = 0.04
    omega: NonNeg = 1.0
    offset: Num = 0.0
    phase: Num = 0.0


class ConstantReference(_Section):
    kind: Literal["constant"] = "constant"
    value: Num = 0.04


class SmoothStepReference(_Section):
    kind: Literal["smooth_step"] = "smooth_step"
    start_value: Num = 0.0
    end_value: Num = 0.04
    start: NonNeg = 0.0
    duration: Pos = 2.0


Reference = Kinded(SineReference, ConstantReference, SmoothStepReference)


class SineDisturbance(_Section):
    kind: Literal["sine"] = "sine"
    amplitude: Num
    omega: NonNeg
    phase: Num = 0.0


class StepDisturbance(_Section):
    kind: Literal["step"] = "step"
    amplitude: Num
    at: NonNeg = 0.0


class ConstantDisturbance(_Section):
    kind: Literal["constant"] = "constant"
    amplitude: Num


DisturbanceItem = Kinded(SineDisturbance, StepDisturbance, ConstantDisturbance)


class SensorsSection(_Section):
    ideal: Bool = False
    position_resolution: Annotated[float, Field(ge=0.0, le=1.0e-3)] = 1.0e-6   # m
    pressure_noise: NonNeg = 300.0         # Pa, standard deviation
    seed: Int(ge=0) = 0
    position_offset: Num = 0.0             # m, added to the measured position
    pressure_offset: Num = 0.0             # Pa, added to each measured pressure


class LimitsSection(_Section):
    u_max: Annotated[float, Field(gt=0.0, le=10.0)] = 10.0


class ValveSection(_Section):
    """Servo-distributor dynamics of the simulated bench (defaults: the ideal valve)."""

    bandwidth_hz: NonNeg = 0.0             # second-order spool bandwidth; 0 = ideal (no lag)
    damping: Pos = 0.7
    dead_zone: NonNeg = 0.0                # V
    offset: Num = 0.0                      # V
    flow_scale: Pos = 1.0                  # multiplier of the flow polynomials' psi term per volt


class PlantSection(_Section):
    mass: Annotated[float, Field(ge=0.01, le=1000.0)] = 3.4   # kg (Table I)
    friction: NonNeg = 50.0                # b_v, N s/m
    area: Pos = 0.0045                     # S, m^2
    half_volume: Pos = 3.40e-4             # V0, m^3 (Table I; the Siconos model used 3.742e-4)
    polytropic: Annotated[float, Field(ge=1.0, le=1.67)] = 1.2  # k
    gas_constant: Pos = 287.0              # r, J/(kg K)
    temperature: Pos = 293.0               # T, K
    supply_pressure: Pos = 7.0e5           # Pa absolute
    exhaust_pressure: Pos = 1.0e5          # Pa absolute
    stroke: Annotated[float, Field(ge=1.0e-3, le=10.0)] = 0.072   # |y| end stops, m (hard stops in the simulation)
    phi: Poly = Field(default_factory=lambda: FrozenList(PHI))
    psi_plus: Poly = Field(default_factory=lambda: FrozenList(PSI_PLUS))
    psi_minus: Poly = Field(default_factory=lambda: FrozenList(PSI_MINUS))
    coulomb_friction: NonNeg = 0.0         # N
    static_friction: NonNeg = 0.0          # N; <= coulomb_friction means no stiction
    stribeck_velocity: Pos = 0.01          # m/s
    valve: ValveSection = _sub(ValveSection)
    start: Literal["equilibrium", "unbalanced"] = "equilibrium"

    @model_validator(mode="after")
    def _cross(self):
        if self.exhaust_pressure >= self.supply_pressure:
            _check([("exhaust_pressure", "must be below plant.supply_pressure")])
        return self


class _Fault(_Section):
    start: NonNeg
    duration: NonNeg = 0.1
    value: Optional[Num] = None


FAULT_KINDS = ("dropout", "stuck", "spike", "nan", "pressure_fail", "valve_stuck", "stall")
FAULT_MODELS = tuple(
    type(f"{k.title().replace('_', '')}Fault", (_Fault,),
         {"__annotations__": {"kind": Literal[k]}, "kind": k, "__module__": __name__})
    for k in FAULT_KINDS)
FaultItem = Kinded(*FAULT_MODELS)


class DelayCyclesSection(_Section):
    command: Int(ge=0) = 0                 # cycles between the controller's u and the valves
    measurement: Int(ge=0) = 0             # cycles between the plant and the controller's sample


class SimSection(_Section):
    substeps: Int(ge=1, le=1000) = 4
    faults: ListOf(FaultItem) = Field(default_factory=FrozenList)
    delay_cycles: DelayCyclesSection = _sub(DelayCyclesSection)


class RecordSection(_Section):
    path: Str = "runs/run.mcap"
    enabled: Bool = True
    queue_size: Int(ge=16, le=1_000_000) = 8192   # cycles buffered between the loop and the writer
    chunk_size: Int(ge=1024) = 65536       # bytes per MCAP chunk
    rotate_mb: NonNeg = 0.0                # 0 = never rotate by size
    rotate_s: NonNeg = 0.0                 # 0 = never rotate by time; else at least 1 s
    writer_priority: Int(ge=0, le=98) = 10  # SCHED_FIFO priority of the writer in realtime runs
    # the recording failed (disk full, writer died or stuck): "safe" = outputs to the safe value,
    # fault record_failed, end the run; "continue" = keep controlling, the rows counted as lost.
    # Either way the run exits 4 (docs/reliability.md)
    on_error: Literal["safe", "continue"] = "safe"

    @model_validator(mode="after")
    def _cross(self):
        problems = []
        if 0.0 < self.rotate_s < 1.0:   # 1e-9 once made 3485 files in 3 s
            problems.append(("rotate_s", f"must be 0 (never) or at least 1 s, got {self.rotate_s!r}"))
        if 0.0 < self.rotate_mb < 0.1:
            problems.append(("rotate_mb", f"must be 0 (never) or at least 0.1 MB, got {self.rotate_mb!r}"))
        _check(problems)
        return self


def _auto_or_bool(v):
    if v is True or v is False or (isinstance(v, str) and v == "auto"):
        return v
    raise ValueError(f"expected auto, true or false, got {_show(v)}")


_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def _host(v: str) -> str:
    try:
        ipaddress.ip_address(v)
        return v
    except ValueError:
        pass
    if _HOSTNAME.match(v):
        return v
    raise ValueError(f"expected an IP address or a host name, got {_show(v)}")


class LiveSection(_Section):
    """The live view (Foxglove WebSocket protocol, served by the recorder's writer process;
    docs/live.md). ``enabled``: ``auto`` = on in realtime runs that record, off in fast mode;
    ``true`` = on in any mode (needs ``record.enabled``); ``false`` = off. ``services``
    (``epneu-run --serve`` only): ``false`` (the default) = none; ``auto`` = the control
    requests as Foxglove services when ``bind`` is a loopback address (any local user can reach
    it: docs/live.md), ``true`` = on any address."""

    enabled: Annotated[Union[Literal["auto"], bool], BeforeValidator(_auto_or_bool)] = "auto"
    bind: Annotated[str, Field(min_length=1), AfterValidator(_host)] = "127.0.0.1"   # elsewhere: an explicit choice
    port: Int(ge=0, le=65535) = 8765       # 0 = any free port (the log names it)
    # serve mode: the daemon's requests as Foxglove services. false = never (the default: the
    # protocol has no authentication and any local user reaches 127.0.0.1, where the control
    # socket admits only its group); auto = when bound to a loopback address only; true = on
    # any address (control over the network)
    services: Annotated[Union[Literal["auto"], bool], BeforeValidator(_auto_or_bool)] = False


_CanId = Int(ge=0, le=0x7FF)


class CanIdsSection(_Section):
    command_p: _CanId = 0x101
    command_n: _CanId = 0x102
    sensors: _CanId = 0x201
    status: _CanId = 0x301


class CanSection(_Section):
    interface: Str = "socketcan"
    channel: Str = "can0"
    dbc: Str = "epneu.dbc"                 # shipped with the package (hal/epneu.dbc); or a path
    bitrate: Int(ge=1) = 1000000
    ids: CanIdsSection = _sub(CanIdsSection)
    stale_after_s: Pos = 0.005
    max_tx_failures: Int(ge=1) = 5
    max_bad_frames_per_s: NonNeg = 10.0
    bad_frames_window_s: Pos = 1.0         # window over which the bad-frame rate is measured
    receive_own_messages: Bool = False
    open_timeout_s: NonNeg = 1.0           # open() waits this long for the first sensor frame
    status_period_s: NonNeg = 0.01         # heartbeat (EPNEU_STATUS) period; 0 = off
    kernel_filters: Bool = True            # let the kernel drop IDs we do not use
    tx_timeout_s: NonNeg = 0.0             # send() timeout; 0 = never block the loop
    bus_options: ScalarMap = Field(default_factory=FrozenDict)  # extra keyword arguments for can.Bus


class SafetySection(_Section):
    stroke_limit: Pos = 0.072
    stroke_margin: NonNeg = 0.002
    v_max: Pos = 1.0
    p_min: NonNeg = 1.0e5
    p_max: Pos = 7.0e5
    stale_cycles: Int(ge=1) = 5
    max_saturated_s: Pos = 0.5
    max_observer_output: Pos = 5000.0
    safe_voltage: Annotated[float, Field(ge=-10.0, le=10.0)] = 0.0
    on_fault: Literal["stay", "exit"] = "stay"
    enabled: Bool = True

    @model_validator(mode="after")
    def _cross(self):
        problems = []
        if self.stroke_margin >= self.stroke_limit:
            problems.append(("stroke_margin", "must be smaller than safety.stroke_limit"))
        if self.p_min >= self.p_max:
            problems.append(("p_min", "must be below safety.p_max"))
        _check(problems)
        return self


class ServeSection(_Section):
    """``epneu-run --serve`` (epneu_rt/serve.py): the daemon as a bench service."""
    socket: Str = "runs/control.sock"     # the control socket (unix stream, mode 0660); the unit: /run/epneu-rt/
    # between experiments: "hold" = a low-gain position hold where the daemon found the piston
    # (or where the last experiment left it), the supervisor on, through the calibrated valve
    # offset (controller.compensation.valve_offset); "safe_value" = both valves at
    # safety.safe_voltage (0 V), which lets a valve's null offset creep the piston to a stop
    idle: Literal["hold", "safe_value"] = "hold"


class Config(_Section):
    """The whole configuration. ``cfg["_base_dir"]`` / ``cfg.base_dir``: the directory
    relative file names resolve against (the config file's; not a key of the schema)."""

    hal: HalSection = _sub(HalSection)
    loop: LoopSection = _sub(LoopSection)
    controller: ControllerSection = _sub(ControllerSection)
    reference: Reference = _sub(SineReference)
    disturbance: ListOf(DisturbanceItem) = Field(
        default_factory=lambda: FrozenList([SineDisturbance(amplitude=500.0, omega=0.5, phase=0.0)]))
    sensors: SensorsSection = _sub(SensorsSection)
    limits: LimitsSection = _sub(LimitsSection)
    plant: PlantSection = _sub(PlantSection)
    sim: SimSection = _sub(SimSection)
    record: RecordSection = _sub(RecordSection)
    can: CanSection = _sub(CanSection)
    safety: SafetySection = _sub(SafetySection)
    live: LiveSection = _sub(LiveSection)
    serve: ServeSection = _sub(ServeSection)

    _base_dir: Optional[str] = PrivateAttr(default=None)

    @property
    def base_dir(self) -> Optional[str]:
        return self._base_dir

    def __getitem__(self, key):
        if key == "_base_dir":
            return self._base_dir
        return super().__getitem__(key)

    @model_validator(mode="after")
    def _cross(self, info: ValidationInfo):
        if self.loop.mode == "fast" and self.hal.backend != "sim":
            _check([("loop.mode", "fast (simulated time) needs hal.backend: sim")])
        if self.live.enabled is True and not self.record.enabled:
            _check([("live.enabled", "true needs record.enabled: true (the recorder's writer "
                     "process serves the live view)")])
        ctx = info.context or {}
        if ctx.get("check_files") and self.hal.backend == "socketcan":
            dbc = locate_dbc(_resolve(ctx.get("base_dir"), self.can.dbc))
            if not os.path.isfile(dbc) or not os.access(dbc, os.R_OK):
                _check([("can.dbc", f"cannot read DBC file {dbc}")])
        return self


# --- plain data ------------------------------------------------------------------
def as_dict(cfg: Any) -> Any:
    """Plain, JSON-able data (dicts, lists, numbers, strings) of a config or a section;
    keys starting with ``_`` (``_base_dir``) are left out."""
    if isinstance(cfg, (_Section, Mapping)):
        return {str(k): as_dict(v) for k, v in cfg.items() if not str(k).startswith("_")}
    if isinstance(cfg, (list, tuple)):
        return [as_dict(v) for v in cfg]
    return cfg


def defaults() -> Config:
    """Every key at its default."""
    return Config()


DEFAULTS: dict[str, Any] = as_dict(defaults())          # the same, as plain data
PLANT_DEFAULTS: dict[str, Any] = DEFAULTS["plant"]


def _show(v) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


# --- YAML -----------------------------------------------------------------------
class _Loader(yaml.SafeLoader):
    """SafeLoader that reads 1e6 and 1.0e-3 as floats (YAML 1.1 wants 1.0e+6) and refuses
    a mapping that repeats a key (:func:`yaml_load` raises :class:`DuplicateKey`)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


class DuplicateKey(yaml.YAMLError):
    def __init__(self, key: str, mark):
        self.key, self.mark = key, mark
        super().__init__(f"duplicate key {key}")


#: the most values a YAML document may expand to, each aliased node counted every time it is
#: used (a 290-byte alias bomb names 10^8); a configuration holds a few hundred
MAX_VALUES = 100_000


class TooLarge(yaml.YAMLError):
    """The document expands to more than ``limit`` values (aliases, or a recursive alias)."""

    def __init__(self, limit: int, recursive: bool = False):
        self.limit, self.recursive = limit, recursive
        super().__init__("a recursive YAML alias" if recursive else f"more than {limit} values")

    def describe(self) -> str:
        return ("holds a recursive alias (an anchor used inside itself)" if self.recursive else
                f"expands to more than {self.limit} values (YAML aliases?)")


def check_nodes(root, limit: int = MAX_VALUES) -> int:
    """Walk a composed YAML node graph before it is built: refuse a mapping that repeats a
    key (:class:`DuplicateKey`) and a document that expands to more than ``limit`` values
    (:class:`TooLarge`). Each node is visited once (an alias is the same node object as its
    anchor): its expanded size is kept and added again wherever it is used, so the walk costs
    the document's own size, not what it expands to. Returns the number of nodes visited."""
    size: dict[int, int] = {}          # id(node) -> values it expands to (node included)
    on_path: set[int] = set()          # nodes being walked: seen again = a recursive alias
    visited = 0
    # explicit stack (deep nesting cannot hit Python's recursion limit): (node, prefix, children done)
    stack = [(root, "", False)]
    while stack:
        node, prefix, done = stack.pop()
        nid = id(node)
        if done:
            on_path.discard(nid)
            if isinstance(node, yaml.MappingNode):
                kids = [c for kv in node.value for c in kv]
            elif isinstance(node, yaml.SequenceNode):
                kids = node.value
            else:
                kids = ()
            total = 1 + sum(size[id(c)] for c in kids)
            if total > limit:
                raise TooLarge(limit)
            size[nid] = total
            continue
        if nid in size:
            continue
        if nid in on_path:
            raise TooLarge(limit, recursive=True)
        visited += 1
        on_path.add(nid)
        stack.append((node, prefix, True))
        kids = []
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for k, v in node.value:
                name = k.value if isinstance(k, yaml.ScalarNode) else None
                sub = f"{prefix}.{name}" if prefix else str(name)
                if name is not None and name != "<<":
                    if name in seen:
                        raise DuplicateKey(sub, k.start_mark)
                    seen.add(name)
                kids += [(k, sub), (v, sub)]
        elif isinstance(node, yaml.SequenceNode):
            kids = [(v, f"{prefix}[{i}]") for i, v in enumerate(node.value)]
        stack.extend((c, sub, False) for c, sub in reversed(kids))   # popped in document order
    return visited


def yaml_load(text: str, limit: int = MAX_VALUES):
    """YAML (1e6 is a float) -> Python data; a repeated key raises :class:`DuplicateKey`, a
    document that expands to more than ``limit`` values :class:`TooLarge` (both before any
    Python object is built)."""
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        check_nodes(node, limit)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" if mark else problem


# --- pipeline ---------------------------------------------------------------------
KINDED_SECTIONS = {"reference"}


def merge(base: Any, new: Any, path: str = "") -> Any:
    """Return base updated by new (see module doc for the rules); plain data out."""
    if isinstance(base, _Section):
        base = as_dict(base)
    if isinstance(new, _Section):
        new = as_dict(new)
    if isinstance(base, dict) and isinstance(new, dict):
        if path in KINDED_SECTIONS and "kind" in new and new["kind"] != base.get("kind"):
            return copy.deepcopy(new)
        out = copy.deepcopy(base)
        for k, v in new.items():
            sub = f"{path}.{k}" if path else str(k)
            out[k] = merge(base[k], v, sub) if k in base else copy.deepcopy(as_dict(v))
        return out
    return copy.deepcopy(as_dict(new))


def parse_set(item: str) -> tuple[list[str], Any]:
    """``a.b.c=YAML`` -> (["a","b","c"], value)."""
    if "=" not in item:
        raise ConfigError(item, "--set expects dotted.key=value")
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(key or item, "--set expects dotted.key=value")
    try:
        value = yaml_load(text) if text.strip() else None
    except DuplicateKey as exc:
        raise ConfigError(f"{key}.{exc.key}", "duplicate key in the --set value") from None
    except TooLarge as exc:
        raise ConfigError(key, f"the --set value {exc.describe()}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(key, f"value is not valid YAML ({_yaml_problem(exc)})") from None
    return key.split("."), value


def _nest(path: list[str], value: Any) -> dict:
    for p in reversed(path):
        value = {p: value}
    return value


#: a configuration file's size bound (a 417-byte alias bomb once expanded into millions of
#: values and took a minute and 1.4 GB before its error; aliases: :data:`MAX_VALUES`)
MAX_FILE_BYTES = 1 << 20


def load_file(path: str) -> dict:
    """Read a YAML configuration file (a mapping); errors name ``--config`` (the file) or the
    repeated key."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)   # bounded: /dev/zero or a huge file is refused
    except OSError as exc:
        raise ConfigError("--config", f"cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError("--config", f"{path} is larger than {MAX_FILE_BYTES // 1024} KiB: not a configuration")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("--config", f"{path} is not UTF-8 text (byte {raw[exc.start]:#04x} at offset "
                          f"{exc.start})") from None
    try:
        data = yaml_load(text)
    except DuplicateKey as exc:
        raise ConfigError(exc.key, f"duplicate key in {path} at line {exc.mark.line + 1}") from None
    except TooLarge as exc:
        raise ConfigError("--config", f"{path} {exc.describe()}: not a configuration") from None
    except yaml.YAMLError as exc:
        raise ConfigError("--config", f"{path} is not valid YAML: {_yaml_problem(exc)}") from None
    if data is None:
        raise ConfigError("--config", f"{path} holds no configuration (empty, or only comments)")
    if not isinstance(data, dict):
        raise ConfigError("--config", f"{path} must hold a mapping at top level, got {type(data).__name__}")
    return data


def build(file_data: dict | None = None, sets: list[str] | tuple = (), base_dir: str | None = None,
          check_files: bool = False, *, typed: bool = True):
    """Defaults <- file <- --set, then validate (all problems at once). ``check_files``: also
    check that files the configuration names can be read (the DBC with hal.backend: socketcan).
    Returns plain dicts, or with ``typed`` a :class:`Config` (module doc)."""
    data = as_dict(DEFAULTS)
    if file_data:
        data = merge(data, file_data)
    for item in sets:
        path, value = parse_set(item)
        data = merge(data, _nest(path, value))
    return validate(data, base_dir=base_dir or os.getcwd(), check_files=check_files, typed=typed)


def load(path: str | list[str] | tuple | None = None, sets: list[str] | tuple = (), *, typed: bool = True):
    """A configuration file (or the defaults) with ``--set`` overrides, validated, named files checked.

    ``path`` may be several files (``--config bench.yaml --config cal.yaml``): each later file
    merges over the earlier ones by the merge rules (mappings key by key, lists and scalars
    replace), then ``--set``. Relative file names in the configuration resolve against the
    first file's folder. A problem names the file it comes from where one of several files
    sets that key."""
    paths = [path] if isinstance(path, str) else [p for p in (path or ()) if p is not None]
    if len(paths) <= 1:
        data = load_file(paths[0]) if paths else {}
        base = os.path.dirname(os.path.abspath(paths[0])) if paths else None
        return build(data, sets, base, check_files=True, typed=typed)
    files = [(p, load_file(p)) for p in paths]
    data = as_dict(DEFAULTS)
    for _p, fd in files:
        data = merge(data, fd)
    base = os.path.dirname(os.path.abspath(paths[0]))
    try:
        return build(data, sets, base, check_files=True, typed=typed)
    except ConfigError as exc:
        raise ConfigError.collect([(k, _with_origin(k, p, files)) for k, p in exc.errors]) from None


def _with_origin(key: str, problem: str, files) -> str:
    """``problem`` plus the last of ``files`` [(path, data)] that sets ``key``, if any."""
    parts = re.sub(r"\[\d+\]", "", key).split(".")
    origin = None
    for path, data in files:
        cur = data
        for part in parts:
            if not isinstance(cur, dict) or part not in cur:
                cur = _MISSING
                break
            cur = cur[part]
        if cur is not _MISSING:
            origin = path
    return f"{problem} (set in {origin})" if origin else problem


_MISSING = object()


def validate(data: Any, base_dir: str | None = None, check_files: bool = False, *, typed: bool = True):
    """Complete data -> :class:`Config` (``typed``) or its plain dicts with ``_base_dir``; or
    :class:`ConfigError` listing every problem."""
    if isinstance(data, Mapping) and not isinstance(data, _Section):
        data = {k: v for k, v in data.items() if k != "_base_dir"}
    try:
        cfg = Config.model_validate(data, context={"check_files": check_files, "base_dir": base_dir})
    except ValidationError as exc:
        raise ConfigError.collect(_problems(exc, data)) from None
    if not typed:
        out = as_dict(cfg)
        out["_base_dir"] = base_dir
        return out
    cfg._base_dir = base_dir
    return cfg


def as_config(cfg: Mapping) -> Config:
    """The :class:`Config` of a validated configuration (plain or typed)."""
    if isinstance(cfg, Config):
        return cfg
    return validate(cfg, base_dir=cfg.get("_base_dir"), typed=True)


def replace(cfg: Mapping, changes: dict):
    """A new config: ``cfg`` with ``changes`` merged in (the merge rules), re-validated; typed
    if ``cfg`` is."""
    return validate(merge(cfg, changes), base_dir=cfg.get("_base_dir"), typed=isinstance(cfg, Config))


# --- error messages -------------------------------------------------------------
def _strip(ann):
    while typing.get_origin(ann) is Annotated:
        ann = typing.get_args(ann)[0]
    return ann


def _model_of(ann, tag=None):
    """The section class an annotation stands for (a kinded union: the member for ``tag``)."""
    ann = _strip(ann)
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    if typing.get_origin(ann) in (Union, types.UnionType):
        members = [m for m in (_model_of(a) for a in typing.get_args(ann)) if m is not None]
        for m in members:
            f = m.model_fields.get("kind")
            if tag is None or (f is not None and f.default == tag):
                return m
    return None


def _item_of(ann):
    ann = _strip(ann)
    if typing.get_origin(ann) in (Union, types.UnionType):   # Optional[list[...]]
        ann = next((a for a in typing.get_args(ann) if a is not type(None)), ann)
        ann = _strip(ann)
    args = typing.get_args(ann)
    return args[0] if typing.get_origin(ann) is list and args else None


def _walk(loc, data):
    """(dotted key, the section class holding the last key, that section's data) for a
    pydantic error location; the kinded unions' tags pydantic inserts are dropped."""
    key, ann, cur = "", Config, data
    parent, parent_data = Config, data
    for e in loc:
        if isinstance(e, int):
            key += f"[{e}]"
            ann = _item_of(ann)
            cur = cur[e] if isinstance(cur, list) and e < len(cur) else None
            continue
        if isinstance(cur, dict) and e not in cur and e == cur.get("kind"):
            continue   # the tag of a discriminated union
        parent = _model_of(ann, cur.get("kind") if isinstance(cur, dict) else None)
        parent_data = cur
        key = f"{key}.{e}" if key else str(e)
        field = parent.model_fields.get(e) if parent is not None else None
        ann = field.annotation if field is not None else None
        cur = cur.get(e) if isinstance(cur, dict) else None
    return key, parent, parent_data


def _expected(ctx_value: str) -> str:
    return ", ".join(s.strip().strip("'") for s in str(ctx_value).replace(" or ", ",").split(","))


def _problems(exc: ValidationError, data: Any) -> list[tuple[str, str]]:
    out = []
    for err in exc.errors():
        loc, typ, inp, ctx = err["loc"], err["type"], err.get("input"), err.get("ctx") or {}
        key, parent, pdata = _walk(loc, data)
        kind = pdata.get("kind") if isinstance(pdata, dict) and _is_kinded(parent) else None
        cause = ctx.get("error")
        if isinstance(cause, _Problems):
            for sub, problem in cause.problems:
                out.append((f"{key}.{sub}" if key else sub, problem))
            continue
        key = key or "<root>"
        if typ == "extra_forbidden":
            allowed = list(parent.model_fields) if parent is not None else []
            if kind is not None:
                problem = (f"unknown key for kind {kind!r} (allowed: "
                           f"{', '.join(k for k in allowed if k != 'kind') or 'none'})")
            else:
                name = key.rsplit(".", 1)[-1]
                close = [s for s in allowed if s.startswith(name[:3])]
                problem = "unknown key" + (f" (did you mean {close[0]}?)" if close else "")
        elif typ == "missing":
            problem = f"required for kind {kind!r}" if kind is not None else "missing"
        elif typ == "union_tag_invalid":
            key += ".kind"
            problem = f"expected one of {_expected(ctx.get('expected_tags'))}; got {_show(ctx.get('tag'))}"
        elif typ == "union_tag_not_found":
            key += ".kind"
            problem = "missing (it chooses which other keys are allowed)"
        elif typ == "literal_error":
            problem = f"expected one of {_expected(ctx.get('expected', ''))}; got {_show(inp)}"
        elif typ == "finite_number":
            problem = f"must be finite, got {inp!r}"
        elif typ in ("float_type", "float_parsing"):
            problem = f"expected a number, got {_show(inp)}"
        elif typ in ("int_type", "int_parsing", "int_from_float"):
            problem = f"expected a whole number, got {_show(inp)}"
        elif typ in ("bool_type", "bool_parsing"):
            problem = f"expected true or false, got {_show(inp)}"
        elif typ in ("string_type", "string_too_short"):
            problem = f"expected a non-empty string, got {_show(inp)}"
        elif typ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
            op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
                  "less_than_equal": "<="}[typ]
            bound = next(iter(ctx.values())) if ctx else "?"
            problem = f"must be {op} {bound:g}, got {inp!r}" if isinstance(bound, (int, float)) \
                else f"must be {op} {bound}, got {inp!r}"
        elif typ in ("too_short", "too_long", "list_type"):
            n = _vec_len(parent, key)
            problem = (f"expected a list of {n} numbers, got {_show(inp)}" if n
                       else f"expected a list, got {_show(inp)}")
        elif typ in ("model_type", "model_attributes_type", "dict_type"):
            problem = f"expected a mapping, got {_show(inp)}"
        elif typ == "value_error" and cause is not None:
            problem = str(cause)
        else:
            problem = err["msg"]
        out.append((key, problem))
    return out


def _is_kinded(model) -> bool:
    """A member of a tagged union: its ``kind`` is one literal (``controller.kind`` is a choice)."""
    field = model.model_fields.get("kind") if model is not None else None
    return field is not None and len(typing.get_args(field.annotation)) == 1


def _vec_len(parent, key: str):
    """The fixed length of the list field ``key`` of ``parent`` (a :func:`Vec`), else None."""
    field = parent.model_fields.get(key.rsplit(".", 1)[-1]) if parent is not None else None
    if field is None:
        return None
    metas = list(field.metadata)
    ann = _strip(field.annotation)
    if typing.get_origin(ann) in (Union, types.UnionType):   # Optional[Vec(n)]
        for a in typing.get_args(ann):
            if typing.get_origin(a) is Annotated:
                metas += typing.get_args(a)[1:]
    for m in metas:
        for c in [m, *getattr(m, "metadata", ())]:
            if getattr(c, "min_length", None) is not None:
                return c.min_length
    return None


# --- helpers ------------------------------------------------------------------------
def _resolve(base_dir: str | None, path: str) -> str:
    if os.path.isabs(path):
        return path
    for base in (base_dir, os.getcwd()):
        if base and os.path.exists(os.path.join(base, path)):
            return os.path.join(base, path)
    return path


def resolve_path(cfg: Mapping, path: str) -> str:
    """A file named in the configuration: absolute; else the first that exists of next to the
    config file, the working directory; else ``path`` unchanged."""
    return _resolve(cfg.get("_base_dir"), path)


def dbc_path(cfg: Mapping) -> str:
    """``can.dbc`` resolved: as :func:`resolve_path`; a name not found there whose file name
    is the shipped layout's (``epneu.dbc``) is the copy shipped inside the package."""
    return locate_dbc(resolve_path(cfg, cfg["can"]["dbc"]))


def controller_plant(cfg: Mapping) -> dict:
    """The plant parameters the controller's model uses (plant + controller.model overrides)."""
    from .control.model import controller_model_section

    return controller_model_section(cfg["plant"], cfg["controller"]["model"])


def dump(cfg: Mapping) -> str:
    """YAML of every key (``--print-config``)."""
    return yaml.safe_dump(as_dict(cfg), sort_keys=False)

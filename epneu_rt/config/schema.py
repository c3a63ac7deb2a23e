"""The schema: every section of the configuration, its keys, their defaults, bounds and
choices, the checks that involve several keys, and :class:`Config` (the whole tree); the
defaults (:func:`defaults`, :data:`DEFAULTS`)."""
from __future__ import annotations

import ipaddress
import os
import re
from collections.abc import Mapping
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import AfterValidator, BeforeValidator, Field, PrivateAttr, ValidationInfo, model_validator

from hal import locate_dbc

from .fields import (Bool, FrozenDict, FrozenList, Int, Kinded, ListOf, NonNeg, Num, Poly, Pos,
                     ScalarMap, Str, Vec, _Section, _sub, as_dict)
from .paths import _resolve
from .polynomials import PHI, PSI_MINUS, PSI_PLUS
from .wording import _check, _show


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
    # m/s: below this |v_hat| the piston sticks, and a reversal of the desired velocity feeds the
    # calibrated friction's flip forward (controller.compensation's Coulomb + breakaway); 0 = off
    stick_velocity: Annotated[float, Field(ge=0.0, le=0.1)] = 0.0
    # the flip's level: `estimate` = F_hat held at the reversal, stepped by the calibrated
    # Coulomb + breakaway; `last_slide` = the external force the last slide saw (F_hat minus the
    # calibrated friction at v_hat), stepped by the breakaway alone (docs/control.md)
    flip_target: Literal["estimate", "last_slide"] = "estimate"
    # s: at a breakaway (the measured position moved breakaway_detect from where the piston
    # stuck) a valve-level pulse this long takes the calibrated Stribeck drop F_s - F_c out of
    # P, bypassing the force loop (docs/control.md, "Round 4"); 0 = off
    breakaway_pulse_s: Annotated[float, Field(ge=0.0, le=0.05)] = 0.0
    breakaway_detect: Annotated[float, Field(gt=0.0, le=1.0e-3)] = 2.0e-6   # m: moved this far: broken loose
    # N/s: while the piston sticks (the measured position at rest) behind the desired motion
    # and a breakaway in that direction was seen lately, P_d is raised fast to
    # breakaway_rate_band short of its level (the last breakaway's measured P there, relative
    # to the load the last slide saw), then the force rate asked of the valve is this until
    # the piston goes; otherwise capped at this within the band (docs/control.md, "Round 5"); 0 = off
    breakaway_rate_limit: Annotated[float, Field(ge=0.0, le=1.0e5)] = 0.0
    breakaway_rate_band: Annotated[float, Field(ge=0.0, le=1000.0)] = 20.0   # N: below the predicted level
    # the Kalman's force estimate F_hat across a gap in the samples (a stall): `shift` = moved by
    # the pneumatic force's change over the gap (the acceleration estimate held); `hold` = held,
    # the acceleration following the measured P (the held command moved P, not the load: docs/control.md, "Round 6b")
    gap_force: Literal["shift", "hold"] = "shift"
    # the load on the carriage: `estimate` = the Kalman's force state alone (F_hat); `measured` =
    # the load cell's reading (Measurement.load_force) low-passed at load_force_filter_hz, fed
    # forward into P_d and a known input of the Kalman, whose force state estimates the rest;
    # no reading (NaN) falls back to the estimate, no fault (docs/control.md, "Round 6a")
    load_force: Literal["estimate", "measured"] = "estimate"
    # Hz: the first-order low-pass on the reading (research/loaded_loop_loadcell.py: the highest
    # corner whose 2 N of load-cell noise puts no more into u than the pressure sensors' 300 Pa)
    load_force_filter_hz: Annotated[float, Field(gt=0.0, le=500.0)] = 30.0
    # Hz: a second-order notch on the force error at the carriage's mode with the load
    # cylinder's air spring (docs/control.md, "Round 6c"; epneu_rt/control/shaping.py); 0 = off
    notch_hz: Annotated[float, Field(ge=0.0, le=500.0)] = 0.0
    notch_width: Annotated[float, Field(gt=0.0, le=10.0)] = 1.2     # the notch's relative width, Delta f / f0
    notch_depth: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.35     # its gain at notch_hz
    # N/m: while the piston slips (|v_hat - v_d| above slip_brake_velocity, the desired motion
    # slower than that) past the desired position, a valve-level command -slip_brake (v_hat -
    # v_d) / B opposes the slip, bypassing the force loop: a virtual air spring of this
    # stiffness, held in P_d and faded out as the piston re-sticks (docs/control.md, "Round
    # 6d"); 0 = off
    slip_brake: Annotated[float, Field(ge=0.0, le=1.0e6)] = 0.0
    # m/s: the slip's threshold, above the estimate's noise while stuck (|v_hat| up to 15 mm/s
    # on the main job, 10 mm/s on the unloaded twin)
    slip_brake_velocity: Annotated[float, Field(gt=0.0, le=0.1)] = 0.02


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
    # N, standard deviation of the load cell's reading (Measurement.load_force, the perturbation
    # actuator's force); 0 = exact (docs/control.md, "Round 6a")
    load_force_noise: NonNeg = 0.0


class LimitsSection(_Section):
    u_max: Annotated[float, Field(gt=0.0, le=10.0)] = 10.0


class ValveSection(_Section):
    """Servo-distributor dynamics of the simulated bench (defaults: the ideal valve)."""

    bandwidth_hz: NonNeg = 0.0             # second-order spool bandwidth; 0 = ideal (no lag)
    damping: Pos = 0.7
    dead_zone: NonNeg = 0.0                # V
    offset: Num = 0.0                      # V
    flow_scale: Pos = 1.0                  # multiplier of the flow polynomials' psi term per volt


class LoadActuatorSection(_Section):
    """``plant.load_actuator``: the twin's perturbation actuator (epneu_rt/sim/load.py,
    docs/load_actuator.md). ``ideal``: F_ext is its reference exactly; ``pid_cylinder``: a
    pneumatic cylinder under its vendor's PID (the other keys; ignored by ``ideal``)."""

    kind: Literal["ideal", "pid_cylinder"] = "ideal"
    kp: NonNeg = 0.0086                    # V/N, the PID's proportional gain
    ki: NonNeg = 0.043                     # V/(N s)
    kd: NonNeg = 0.0                       # V s/N
    force_per_volt_s: Pos = 2900.0         # N/s of force build-up per V of valve opening
    stiffness: NonNeg = 71500.0            # N/m, the load cylinder's air spring against the carriage
    valve_limit: Pos = 10.0                # V, the valve's command range
    valve_bandwidth_hz: NonNeg = 60.0      # Hz, first-order valve; 0 = no lag
    rod_mass: NonNeg = 0.6                 # kg added to the carriage
    seal_friction: NonNeg = 15.0           # N of Coulomb friction added to the carriage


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
    load_actuator: LoadActuatorSection = _sub(LoadActuatorSection)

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
    load_command: _CanId = 0x103           # EPNEU_LOAD_CMD, sent when load.enabled
    load_sensor: _CanId = 0x202            # EPNEU_LOAD_SENSOR, read when load.enabled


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


class LoadSection(_Section):
    """The perturbation actuator on the bench (issue 27): with ``enabled`` the daemon sends it
    the ``disturbance`` section as its force reference from each experiment's t = 0 (frame
    EPNEU_LOAD_CMD), refuses to arm beyond its limits, and drives it to 0 N in every safe state."""

    enabled: Bool = False
    max_force: Pos = 1500.0                # N, |F_ext,ref| the load may be asked for
    max_rate: Pos = 20000.0                # N/s, |dF_ext,ref/dt| (one period's change / period)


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
    load: LoadSection = _sub(LoadSection)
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



def defaults() -> Config:
    """Every key at its default."""
    return Config()


DEFAULTS: dict[str, Any] = as_dict(defaults())          # the same, as plain data
PLANT_DEFAULTS: dict[str, Any] = DEFAULTS["plant"]

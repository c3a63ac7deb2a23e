"""Configuration: defaults -> YAML file -> ``--set`` overrides -> validation.

Every key has a default here (the embedded default is ``configs/sim.yaml``'s
content); a file only states what differs. Validation knows every key: an
unknown key, a wrong type or an out-of-range value raises :class:`ConfigError`
whose message names the dotted key and the problem, in one line.

Merging rules: mappings merge key by key, except "kinded" sections (a mapping
with a ``kind`` key, e.g. ``reference``) which a new value replaces whole when
it names a different kind; lists and scalars replace. ``null`` is allowed only
where the spec says so (``controller.tracking_q``).
"""
from __future__ import annotations

import copy
import math
import os
from typing import Any

import yaml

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

PLANT_DEFAULTS = {
    "mass": 3.4,                 # kg (Table I)
    "friction": 50.0,            # b_v, N s/m
    "area": 0.0045,              # S, m^2
    "half_volume": 3.40e-4,      # V0, m^3 (Table I; the Siconos model used 3.742e-4)
    "polytropic": 1.2,           # k
    "gas_constant": 287.0,       # r, J/(kg K)
    "temperature": 293.0,        # T, K
    "supply_pressure": 7.0e5,    # Pa absolute
    "exhaust_pressure": 1.0e5,   # Pa absolute
    "stroke": 0.072,             # |y| end stops, m (hard stops in the simulation)
    "phi": [c * _SCALE for c in _PHI_S],
    "psi_plus": [c * _SCALE for c in _PSI_PLUS_S],
    "psi_minus": [c * _SCALE for c in _PSI_MINUS_S],
}

# the bench twin's effects (epneu_rt/sim/effects.py, docs/bench_twin.md): simulated world only,
# not the controller's model; every value here is "off" (the idealised plant)
TWIN_PLANT_DEFAULTS = {
    "coulomb_friction": 0.0,     # N
    "static_friction": 0.0,      # N, breakaway (Stribeck peak); <= coulomb_friction: none
    "stribeck_velocity": 0.01,   # m/s
    "valve": {"bandwidth_hz": 0.0, "damping": 0.7, "dead_zone": 0.0, "offset": 0.0, "flow_scale": 1.0},
    "start": "unbalanced",       # unbalanced | equilibrium
}

DEFAULTS: dict[str, Any] = {
    "hal": {"backend": "sim"},
    "loop": {
        "rate_hz": 1000.0,
        "mode": "realtime",          # realtime | fast
        "duration": 10.0,            # s; 0 = until signalled
        "trigger": "timer",          # timer | sensor_frame
        "trigger_timeout_s": 0.1,    # sensor_frame: no frame for this long -> sensor_stale fault
        "overrun_policy": "fault",   # fault | count (count only: never latch on overruns)
        "overrun_fault_streak": 10,  # consecutive overruns that fault under policy "fault"
        "priority": 80,              # SCHED_FIFO priority when permitted; 0 = do not ask
        "cpu": None,                 # CPU affinity (int) or null
        "lock_memory": True,
        "busy_wait_us": 0.0,         # spin this long before each deadline (trades CPU for latency)
    },
    "controller": {
        "kind": "ismc",              # ismc | ism_sign
        "tf": 2.0,                   # predefined convergence time, s
        "q": [1.0, 1.0, 1.0],        # Riccati weight diag (R = 1); the paper's Q = I
        "tracking_q": [1.0e6, 1.0e4, 1.0e2],  # LQ weight diag of the 2-DOF tracking gain, or null
        "psi_form": "estimated_acceleration",  # printed | estimated_acceleration (see docs/control.md)
        "estimator": "auto",         # auto | exact | levant
        "differentiator": {"L": 10.0},
        # see epneu_rt/control/kalman.py and docs/output_feedback.md
        "kalman": {"q_force_rate": 1.0e6, "r_position": 1.0e-6, "r_pressure": 300.0, "q_pneumatic": 1.0e5},
        "observer": {
            "k1": 100.0,
            "k2": 100.0,
            "G": [0.0, 0.0, 1.0],
            "rho": 40.0,             # declared bound on |G B dDelta/dt| for gain condition (13)
            "discretisation": "implicit",  # implicit | explicit
        },
        "sign_gain": 150.0,          # ism_sign: gain of -G sign(s), m/s^3
        "model": {},                 # overrides of plant parameters for the controller's model
    },
    "reference": {"kind": "sine", "amplitude": 0.04, "omega": 1.0, "offset": 0.0, "phase": 0.0},
    "disturbance": [{"kind": "sine", "amplitude": 500.0, "omega": 0.5, "phase": 0.0}],
    "sensors": {
        "ideal": False,
        "position_resolution": 1.0e-6,  # m
        "pressure_noise": 300.0,        # Pa, standard deviation
        "seed": 0,
        "position_offset": 0.0,         # m, added to the reading (bench twin)
        "pressure_offset": 0.0,         # Pa, added to both readings (bench twin)
    },
    "limits": {"u_max": 10.0},
    "plant": {**copy.deepcopy(PLANT_DEFAULTS), **copy.deepcopy(TWIN_PLANT_DEFAULTS)},
    "sim": {"substeps": 4, "faults": [], "delay_cycles": {"command": 0, "measurement": 0}},
    "record": {
        "path": "runs/run.mcap",
        "enabled": True,
        "queue_size": 8192,          # cycles buffered between the loop and the writer thread
        "chunk_size": 65536,         # bytes per MCAP chunk
        "rotate_mb": 0.0,            # 0 = never rotate by size
        "rotate_s": 0.0,             # 0 = never rotate by time
        "writer_priority": 10,       # SCHED_FIFO priority of the writer process in realtime runs; 0 = SCHED_OTHER
    },
    "can": {
        "interface": "socketcan",
        "channel": "can0",
        "dbc": "epneu.dbc",               # shipped with the package (hal/epneu.dbc); or a path
        "bitrate": 1000000,
        "ids": {"command_p": 0x101, "command_n": 0x102, "sensors": 0x201, "status": 0x301},
        "stale_after_s": 0.005,
        "max_tx_failures": 5,
        "max_bad_frames_per_s": 10.0,
        "bad_frames_window_s": 1.0,  # window over which the bad-frame rate is measured
        "receive_own_messages": False,
        "open_timeout_s": 1.0,       # open() waits this long for the first sensor frame
        "status_period_s": 0.01,     # heartbeat (EPNEU_STATUS) period; 0 = off
        "kernel_filters": True,      # let the kernel drop IDs we do not use
        "tx_timeout_s": 0.0,         # send() timeout; 0 = never block the loop
        "bus_options": {},           # extra keyword arguments for can.Bus (interface-specific)
    },
    "safety": {
        "stroke_limit": 0.072,
        "stroke_margin": 0.002,
        "v_max": 1.0,
        "p_min": 1.0e5,
        "p_max": 7.0e5,
        "stale_cycles": 5,
        "max_saturated_s": 0.5,
        "max_observer_output": 5000.0,
        "safe_voltage": 0.0,
        "on_fault": "stay",          # stay | exit
        "enabled": True,
    },
}


# --- spec --------------------------------------------------------------------
class _S:
    """A leaf of the spec: check(value, key) -> normalised value or raise."""

    nullable = False

    def check(self, v, key):
        raise NotImplementedError


class Num(_S):
    def __init__(self, lo=-math.inf, hi=math.inf, lo_open=False, integer=False, nullable=False):
        self.lo, self.hi, self.lo_open, self.integer, self.nullable = lo, hi, lo_open, integer, nullable

    def check(self, v, key):
        if v is None and self.nullable:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(key, f"expected a {'whole ' if self.integer else ''}number, got {_show(v)}")
        if self.integer and float(v) != int(v):
            raise ConfigError(key, f"expected a whole number, got {v!r}")
        if not math.isfinite(v):
            raise ConfigError(key, f"must be finite, got {v!r}")
        if (v <= self.lo if self.lo_open else v < self.lo) or v > self.hi:
            lo = "(" if self.lo_open else "["
            raise ConfigError(key, f"{v!r} is out of range {lo}{self.lo}, {self.hi}]")
        return int(v) if self.integer else float(v)


class Choice(_S):
    def __init__(self, *options):
        self.options = options

    def check(self, v, key):
        if v not in self.options:
            raise ConfigError(key, f"expected one of {', '.join(map(str, self.options))}; got {_show(v)}")
        return v


class Bool(_S):
    def check(self, v, key):
        if not isinstance(v, bool):
            raise ConfigError(key, f"expected true or false, got {_show(v)}")
        return v


class Str(_S):
    def __init__(self, nullable=False):
        self.nullable = nullable

    def check(self, v, key):
        if v is None and self.nullable:
            return None
        if not isinstance(v, str) or not v:
            raise ConfigError(key, f"expected a non-empty string, got {_show(v)}")
        return v


class Vec(_S):
    def __init__(self, n, lo=-math.inf, nullable=False):
        self.n, self.lo, self.nullable = n, lo, nullable

    def check(self, v, key):
        if v is None and self.nullable:
            return None
        if not isinstance(v, (list, tuple)) or len(v) != self.n:
            raise ConfigError(key, f"expected a list of {self.n} numbers, got {_show(v)}")
        return [Num(lo=self.lo).check(x, f"{key}[{i}]") for i, x in enumerate(v)]


class Kinded(_S):
    """A mapping with a ``kind`` key choosing which other keys are allowed."""

    def __init__(self, kinds: dict[str, dict[str, tuple[_S, Any]]]):
        self.kinds = kinds  # kind -> {field: (spec, default or REQUIRED)}

    def check(self, v, key):
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a mapping with a 'kind', got {_show(v)}")
        kind = v.get("kind")
        if kind not in self.kinds:
            raise ConfigError(f"{key}.kind", f"expected one of {', '.join(self.kinds)}; got {_show(kind)}")
        fields = self.kinds[kind]
        out = {"kind": kind}
        for name, value in v.items():
            if name == "kind":
                continue
            if name not in fields:
                raise ConfigError(f"{key}.{name}", f"unknown key for kind {kind!r} (allowed: {', '.join(fields) or 'none'})")
            out[name] = fields[name][0].check(value, f"{key}.{name}")
        for name, (spec, default) in fields.items():
            if name not in out:
                if default is REQUIRED:
                    raise ConfigError(f"{key}.{name}", f"required for kind {kind!r}")
                out[name] = default
        return out


class Mapping(_S):
    """A free-form mapping of names to scalars (passed through to a library)."""

    def check(self, v, key):
        if v is None:
            return {}
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a mapping, got {_show(v)}")
        for k, x in v.items():
            if not isinstance(k, str) or isinstance(x, (dict, list)):
                raise ConfigError(f"{key}.{k}", f"expected a scalar value, got {_show(x)}")
        return dict(v)


class ListOf(_S):
    def __init__(self, item: _S):
        self.item = item

    def check(self, v, key):
        if v is None:
            return []
        if not isinstance(v, list):
            raise ConfigError(key, f"expected a list, got {_show(v)}")
        return [self.item.check(x, f"{key}[{i}]") for i, x in enumerate(v)]


REQUIRED = object()
_POS = dict(lo=0.0, lo_open=True)
POLY = Vec(6)

PLANT_SPEC = {
    "mass": Num(**_POS), "friction": Num(lo=0.0), "area": Num(**_POS),
    "half_volume": Num(**_POS), "polytropic": Num(lo=1.0, hi=1.67),
    "gas_constant": Num(**_POS), "temperature": Num(**_POS),
    "supply_pressure": Num(**_POS), "exhaust_pressure": Num(**_POS),
    "stroke": Num(**_POS), "phi": POLY, "psi_plus": POLY, "psi_minus": POLY,
}

REFERENCE_SPEC = Kinded({
    "sine": {"amplitude": (Num(), 0.04), "omega": (Num(lo=0.0), 1.0),
             "offset": (Num(), 0.0), "phase": (Num(), 0.0)},
    "constant": {"value": (Num(), 0.04)},
    "smooth_step": {"start_value": (Num(), 0.0), "end_value": (Num(), 0.04),
                    "start": (Num(lo=0.0), 0.0), "duration": (Num(**_POS), 2.0)},
})

DISTURBANCE_SPEC = ListOf(Kinded({
    "sine": {"amplitude": (Num(), REQUIRED), "omega": (Num(lo=0.0), REQUIRED), "phase": (Num(), 0.0)},
    "step": {"amplitude": (Num(), REQUIRED), "at": (Num(lo=0.0), 0.0)},
    "constant": {"amplitude": (Num(), REQUIRED)},
}))

FAULT_KINDS = ("dropout", "stuck", "spike", "nan", "pressure_fail", "valve_stuck", "stall")
FAULT_SPEC = ListOf(Kinded({k: {"start": (Num(lo=0.0), REQUIRED), "duration": (Num(lo=0.0), 0.1),
                                "value": (Num(nullable=True), None)} for k in FAULT_KINDS}))

SPEC: dict[str, Any] = {
    "hal": {"backend": Choice("sim", "socketcan")},
    "loop": {
        "rate_hz": Num(lo=1.0, hi=20000.0), "mode": Choice("realtime", "fast"),
        "duration": Num(lo=0.0), "trigger": Choice("timer", "sensor_frame"),
        "trigger_timeout_s": Num(**_POS),
        "overrun_policy": Choice("count", "fault"), "overrun_fault_streak": Num(lo=1, integer=True),
        "priority": Num(lo=0, hi=99, integer=True), "cpu": Num(lo=0, integer=True, nullable=True),
        "lock_memory": Bool(), "busy_wait_us": Num(lo=0.0, hi=1000.0),
    },
    "controller": {
        "kind": Choice("ismc", "ism_sign"),
        "tf": Num(**_POS),
        "q": Vec(3, lo=0.0),
        "tracking_q": Vec(3, lo=0.0, nullable=True),
        "psi_form": Choice("printed", "estimated_acceleration"),
        "estimator": Choice("auto", "exact", "levant", "levant_filtering", "kalman"),
        "kalman": {"q_force_rate": Num(lo=0.0), "r_position": Num(**_POS), "r_pressure": Num(**_POS),
                   "q_pneumatic": Num(**_POS)},
        "differentiator": {"L": Num(**_POS)},
        "observer": {"k1": Num(lo=0.0), "k2": Num(lo=0.0), "G": Vec(3), "rho": Num(lo=0.0),
                     "discretisation": Choice("implicit", "explicit")},
        "sign_gain": Num(lo=0.0),
        "model": {k: v for k, v in PLANT_SPEC.items()},  # partial: only given keys
    },
    "reference": REFERENCE_SPEC,
    "disturbance": DISTURBANCE_SPEC,
    "sensors": {"ideal": Bool(), "position_resolution": Num(lo=0.0), "pressure_noise": Num(lo=0.0),
                "seed": Num(lo=0, integer=True), "position_offset": Num(), "pressure_offset": Num()},
    "limits": {"u_max": Num(**_POS, hi=10.0)},
    "plant": {**PLANT_SPEC,
              "coulomb_friction": Num(lo=0.0), "static_friction": Num(lo=0.0), "stribeck_velocity": Num(**_POS),
              "valve": {"bandwidth_hz": Num(lo=0.0), "damping": Num(**_POS), "dead_zone": Num(lo=0.0),
                        "offset": Num(), "flow_scale": Num(**_POS)},
              "start": Choice("unbalanced", "equilibrium")},
    "sim": {"substeps": Num(lo=1, hi=1000, integer=True), "faults": FAULT_SPEC,
            "delay_cycles": {"command": Num(lo=0, integer=True), "measurement": Num(lo=0, integer=True)}},
    "record": {"path": Str(), "enabled": Bool(), "queue_size": Num(lo=16, integer=True),
               "chunk_size": Num(lo=1024, integer=True), "rotate_mb": Num(lo=0.0), "rotate_s": Num(lo=0.0),
               "writer_priority": Num(lo=0, hi=98, integer=True)},
    "can": {
        "interface": Str(), "channel": Str(), "dbc": Str(), "bitrate": Num(lo=1, integer=True),
        "ids": {k: Num(lo=0, hi=0x7FF, integer=True) for k in ("command_p", "command_n", "sensors", "status")},
        "stale_after_s": Num(**_POS), "max_tx_failures": Num(lo=1, integer=True),
        "max_bad_frames_per_s": Num(lo=0.0), "bad_frames_window_s": Num(**_POS),
        "receive_own_messages": Bool(), "open_timeout_s": Num(lo=0.0), "status_period_s": Num(lo=0.0),
        "kernel_filters": Bool(), "tx_timeout_s": Num(lo=0.0), "bus_options": Mapping(),
    },
    "safety": {
        "stroke_limit": Num(**_POS), "stroke_margin": Num(lo=0.0), "v_max": Num(**_POS),
        "p_min": Num(lo=0.0), "p_max": Num(**_POS), "stale_cycles": Num(lo=1, integer=True),
        "max_saturated_s": Num(**_POS), "max_observer_output": Num(**_POS),
        "safe_voltage": Num(lo=-10.0, hi=10.0), "on_fault": Choice("stay", "exit"), "enabled": Bool(),
    },
}

# Sections that hold partial overrides: every key optional, none defaulted.
_PARTIAL = {("controller", "model")}


def _show(v) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


# --- loading -----------------------------------------------------------------
class _Loader(yaml.SafeLoader):
    """SafeLoader that reads 1e6 and 1.0e-3 as floats (YAML 1.1 wants 1.0e+6)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    __import__("re").compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", __import__("re").X),
    list("-+0123456789."))


def yaml_load(text: str):
    return yaml.load(text, Loader=_Loader)


KINDED_SECTIONS = {"reference"}


def merge(base: Any, new: Any, path: str = "") -> Any:
    """Return base updated by new (see module doc for the rules)."""
    if isinstance(base, dict) and isinstance(new, dict):
        if path in KINDED_SECTIONS and "kind" in new and new["kind"] != base.get("kind"):
            return copy.deepcopy(new)
        out = copy.deepcopy(base)
        for k, v in new.items():
            sub = f"{path}.{k}" if path else str(k)
            out[k] = merge(base[k], v, sub) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(new)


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
    except yaml.YAMLError as exc:
        raise ConfigError(key, f"value is not valid YAML ({_yaml_problem(exc)})") from None
    return key.split("."), value


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" if mark else problem


def _nest(path: list[str], value: Any) -> dict:
    for p in reversed(path):
        value = {p: value}
    return value


def load_file(path: str) -> dict:
    """Read a YAML configuration file (a mapping); errors name the file."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise ConfigError("--config", f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        data = yaml_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("--config", f"{path} is not valid YAML: {_yaml_problem(exc)}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("--config", f"{path} must hold a mapping at top level, got {type(data).__name__}")
    return data


def build(file_data: dict | None = None, sets: list[str] | tuple = (), base_dir: str | None = None) -> dict:
    """Defaults <- file <- --set, then validate. Returns a complete, normalised config."""
    cfg = copy.deepcopy(DEFAULTS)
    if file_data:
        cfg = merge(cfg, file_data)
    for item in sets:
        path, value = parse_set(item)
        cfg = merge(cfg, _nest(path, value))
    cfg = validate(cfg)
    cfg["_base_dir"] = base_dir or os.getcwd()
    return cfg


def load(path: str | None = None, sets: list[str] | tuple = ()) -> dict:
    data = load_file(path) if path else {}
    base = os.path.dirname(os.path.abspath(path)) if path else None
    return build(data, sets, base)


def validate(cfg: Any) -> dict:
    return _check_tree(cfg, SPEC, "", partial=False)


def _check_tree(value: Any, spec: Any, key: str, partial: bool) -> Any:
    if isinstance(spec, _S):
        return spec.check(value, key or "<root>")
    # spec is a mapping of sub-specs
    if not isinstance(value, dict):
        raise ConfigError(key or "<root>", f"expected a mapping, got {_show(value)}")
    out = {}
    for k, v in value.items():
        sub = f"{key}.{k}" if key else str(k)
        if k == "_base_dir" and not key:
            continue
        if k not in spec:
            close = [s for s in spec if s.startswith(str(k)[:3])]
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ConfigError(sub, f"unknown key{hint}")
        child_partial = tuple(sub.split(".")) in _PARTIAL
        out[k] = _check_tree(v, spec[k], sub, child_partial)
    if not partial:
        for k in spec:
            if k not in out:
                sub = f"{key}.{k}" if key else k
                raise ConfigError(sub, "missing")
    return out


def resolve_path(cfg: dict, path: str) -> str:
    """A file named in the configuration: absolute; else the first that exists of next to the
    config file, the working directory; else ``path`` unchanged."""
    if os.path.isabs(path):
        return path
    for base in (cfg.get("_base_dir"), os.getcwd()):
        if base and os.path.exists(os.path.join(base, path)):
            return os.path.join(base, path)
    return path


def dbc_path(cfg: dict) -> str:
    """``can.dbc`` resolved: as :func:`resolve_path`; a name not found there whose file name
    is the shipped layout's (``epneu.dbc``) is the copy shipped inside the package."""
    return locate_dbc(resolve_path(cfg, cfg["can"]["dbc"]))


def controller_plant(cfg: dict) -> dict:
    """The plant parameters the controller's model uses (plant + controller.model overrides)."""
    from .control.model import controller_model_section

    return controller_model_section(cfg["plant"], cfg["controller"]["model"])


def dump(cfg: dict) -> str:
    return yaml.safe_dump({k: v for k, v in cfg.items() if not k.startswith("_")}, sort_keys=False)

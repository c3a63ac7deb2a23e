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

The package, one job a module: :mod:`.schema` (the sections, :class:`Config`, the defaults) on
:mod:`.fields` (the section base, field types, immutable containers); :mod:`.loading` (YAML,
merge, ``--set``, load/build/validate/replace, ``--print-config``); :mod:`.wording` (a
validation error -> one line per problem); :mod:`.paths` (files the configuration names);
:mod:`.polynomials` (the bench's flow polynomials). Every name is re-exported here:
``from epneu_rt.config import X`` is the interface.
"""
from ..errors import ConfigError
from .fields import (Bool, FrozenDict, FrozenList, Int, Kinded, ListOf, NonNeg, Num, Poly, Pos,
                     ScalarMap, Str, Vec, as_dict)
from .loading import (KINDED_SECTIONS, MAX_FILE_BYTES, MAX_VALUES, DuplicateKey, TooLarge, _Loader,
                      _yaml_problem, as_config, build, check_nodes, controller_plant, dump, load,
                      load_file, merge, parse_set, replace, validate, yaml_load)
from .paths import dbc_path, resolve_path
from .polynomials import PHI, PSI_MINUS, PSI_PLUS, SICONOS_C
from .schema import (DEFAULTS, FAULT_KINDS, FAULT_MODELS, PLANT_DEFAULTS, CanIdsSection, CanSection,
                     CascadeSection, CompensationSection, ConstantDisturbance, ConstantReference,
                     Config, ControllerSection, DelayCyclesSection, DifferentiatorSection,
                     DisturbanceItem, FaultItem, HalSection, KalmanSection, LimitsSection,
                     LiveSection, LoadActuatorSection, LoadSection, LoopSection, ModelOverrides, ObserverSection, PlantSection,
                     RecordSection, Reference, SafetySection, SensorsSection, ServeSection,
                     SimSection, SineDisturbance, SineReference, SmoothStepReference,
                     StepDisturbance, ValveSection, defaults)

__all__ = [
    # schema
    "Config", "defaults", "DEFAULTS", "PLANT_DEFAULTS", "FAULT_KINDS", "FAULT_MODELS",
    "HalSection", "LoopSection", "ControllerSection", "DifferentiatorSection", "KalmanSection",
    "ObserverSection", "ModelOverrides", "CompensationSection", "CascadeSection",
    "Reference", "SineReference", "ConstantReference", "SmoothStepReference",
    "DisturbanceItem", "SineDisturbance", "StepDisturbance", "ConstantDisturbance",
    "SensorsSection", "LimitsSection", "ValveSection", "PlantSection", "FaultItem",
    "DelayCyclesSection", "SimSection", "RecordSection", "LiveSection", "CanIdsSection",
    "CanSection", "SafetySection", "ServeSection", "LoadSection", "LoadActuatorSection",
    # fields
    "FrozenList", "FrozenDict", "as_dict", "Num", "Pos", "NonNeg", "Bool", "Str", "Int", "Vec",
    "ListOf", "Kinded", "ScalarMap", "Poly",
    # loading
    "load", "build", "validate", "replace", "as_config", "merge", "parse_set", "load_file",
    "yaml_load", "check_nodes", "dump", "controller_plant", "DuplicateKey", "TooLarge",
    "MAX_VALUES", "MAX_FILE_BYTES", "KINDED_SECTIONS",
    # paths, polynomials, errors
    "resolve_path", "dbc_path", "PHI", "PSI_PLUS", "PSI_MINUS", "SICONOS_C", "ConfigError",
]

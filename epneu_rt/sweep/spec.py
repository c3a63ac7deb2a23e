"""The sweep specification (YAML, validated with pydantic v2) and its expansion into runs.

A spec::

    name: eight-cases                     # optional; default: the file's stem
    base: ../configs/ideal.yaml           # relative to the spec file; omitted: the embedded default
    overrides:                            # dotted key -> YAML value, applied to every run
      sensors.ideal: true
    grid:                                 # cartesian product; a list, or a mapping label -> value
      controller.tf: [2, 3, 4, 5]
      reference:
        sine: {kind: sine, amplitude: 0.04, omega: 1.0}
        constant: {kind: constant, value: 0.04}
    draws:                                # random draws (Monte Carlo); with a grid: each grid point
      n: 200                              # gets the same n draws
      seed: 1
      keys:
        controller.tf: {dist: uniform, low: 2, high: 5}
        plant.mass: {dist: normal, mean: 3.4, std: 0.17}
        controller.differentiator.L: {dist: log-uniform, low: 3, high: 30}
        controller.estimator: {dist: choice, values: [auto, kalman]}
        sensors.seed: {dist: integers, low: 0, high: 1000000}
    collect:                              # dotted paths into epneu-run's summary JSON
      - tracking.max_abs_sigma_after_tf
      - {key: control.max_abs_u, label: "max abs u V", format: ".3f"}
    bounds:                               # pass/fail: every bound holds and the run exited 0
      - tracking.max_abs_sigma_after_tf <= 5e-4
    keep_mcap: false                      # keep each run's MCAP log (out/mcap/RUN_ID.mcap)
    report: {metric: tracking.max_abs_sigma_after_tf, heatmap: [controller.tf, reference]}

Every error is one line naming the key (:class:`SpecError`); ``epneu-sweep`` prints it and
exits 2, as ``epneu-run`` does for a configuration.

This module reads a spec, checks it against its base configuration and expands it into runs;
the model itself (the keys, their types and bounds, ``bounds`` parsing, the error text) is
:mod:`epneu_rt.sweep.schema`, whose names are importable from here as before.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
import stat
import zlib
from dataclasses import dataclass, field
from typing import Any

import yaml
from pydantic import ValidationError

from .. import config as config_mod
from ..errors import ConfigError
from .schema import (DIST_NAMES, MAX_RUNS_DEFAULT, MAX_RUNS_LIMIT, OPS, RESERVED_KEYS,  # noqa: F401 (re-exported)
                     SUMMARY_SECTIONS, Bound, Choice, Collect, Draws, Integers, LogUniform, Normal, Report,
                     Spec, SpecError, Uniform, _first_error, _KEY, _show, folder_name_problem, parse_bound)

#: a spec or its base is a small text file: larger (or a device, a FIFO) is refused unread
MAX_FILE_BYTES = config_mod.MAX_FILE_BYTES


def _read_text(key: str, path: str) -> tuple[str, bytes]:
    """(text, bytes) of a small regular file; :class:`SpecError` naming ``key`` for a device, a
    FIFO, a directory or a file over :data:`MAX_FILE_BYTES`, found before reading (and the
    read is bounded all the same: a file may grow). Never quotes the file's content."""
    try:
        with open(path, "rb", opener=lambda p, flags: os.open(p, flags | os.O_NONBLOCK)) as fh:
            st = os.fstat(fh.fileno())    # the file opened, not a name that may change
            if stat.S_ISDIR(st.st_mode):
                raise SpecError(key, f"{path} is a directory, not a file")
            if not stat.S_ISREG(st.st_mode):
                raise SpecError(key, f"{path} is not a regular file (a device, a FIFO or a socket)")
            if st.st_size > MAX_FILE_BYTES:
                raise SpecError(key, f"{path} is larger than {MAX_FILE_BYTES // 1024} KiB ({st.st_size} bytes)")
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise SpecError(key, f"cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise SpecError(key, f"{path} is larger than {MAX_FILE_BYTES // 1024} KiB")
    try:
        return raw.decode("utf-8"), raw
    except UnicodeDecodeError as exc:
        raise SpecError(key, f"{path} is not UTF-8 text (at byte offset {exc.start})") from None


def _check_base(path: str, text: str) -> None:
    """The base is shaped as an epneu-rt configuration (a YAML mapping of configuration
    sections), else one line that quotes nothing of it: a base named by mistake (or on
    purpose: ``base: ../../etc/shadow``) must not have its first line echoed in an "unknown
    key" error. Its keys and values are validated with the spec's settings (:func:`check`)."""
    try:
        data = config_mod.yaml_load(text)
    except config_mod.DuplicateKey as exc:
        raise SpecError("base", f"{path}: a duplicate key at line {exc.mark.line + 1}") from None
    except config_mod.TooLarge as exc:
        raise SpecError("base", f"{path} {exc.describe()}: not a configuration") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "mark", None)
        where = f" (at line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise SpecError("base", f"{path} is not valid YAML{where}: not an epneu-rt configuration") from None
    if data is None:
        raise SpecError("base", f"{path} holds no configuration (empty, or only comments)")
    sections = set(config_mod.DEFAULTS)
    if not isinstance(data, dict) or not all(isinstance(k, str) and k in sections for k in data):
        raise SpecError("base", f"{path} is not an epneu-rt configuration (expected a mapping of its sections: "
                                f"{', '.join(config_mod.DEFAULTS)})")


def count_runs(spec: Spec) -> int:
    """The number of runs the spec expands to, from the lengths alone (nothing expanded)."""
    n = spec.draws.n if spec.draws else 1
    for vals in spec.grid.values():
        n *= len(vals)
    return n


def _check_size(spec: Spec) -> None:
    n = count_runs(spec)
    if n <= spec.max_runs:
        return
    axes = " x ".join(str(len(v)) for v in spec.grid.values())
    if spec.grid and spec.draws:
        key, what = "grid", f"{axes} grid points x draws.n {spec.draws.n}"
    elif spec.draws:
        key, what = "draws.n", f"{spec.draws.n} draws"
    else:
        key, what = "grid", f"a {axes} grid"
    raise SpecError(key, f"{what} = {n} runs, above max_runs = {spec.max_runs} (the spec may set max_runs up to "
                         f"{MAX_RUNS_LIMIT}; split a larger study into several sweeps)")


# --- loading ---------------------------------------------------------------------------------
@dataclass
class LoadedSpec:
    spec: Spec
    path: str                      # the spec file
    name: str
    base: str | None               # absolute path of the base configuration, or None
    base_digest: str               # sha256 of the base file's text (part of every run id)
    base_text: str | None = None   # the base file's text as read (and hashed) once


def load(path: str) -> LoadedSpec:
    """Read and validate a spec file; :class:`SpecError` (one line) on any problem. The spec and
    its base are read only if they are small regular files; the number of runs is checked
    against ``max_runs`` before anything is expanded or built."""
    text, _ = _read_text("SPEC", path)
    try:
        data = config_mod.yaml_load(text)
    except config_mod.TooLarge as exc:
        raise SpecError("SPEC", f"{path} {exc.describe()}: not a sweep specification") from None
    except yaml.YAMLError as exc:
        raise SpecError("SPEC", f"{path} is not valid YAML: {config_mod._yaml_problem(exc)}") from None
    if not isinstance(data, dict):
        raise SpecError("SPEC", f"{path} must hold a mapping at top level, got {type(data).__name__}")
    try:
        spec = Spec.model_validate(data)
    except ValidationError as exc:
        raise _first_error(exc) from None
    name = spec.name
    if name is None:
        name = os.path.splitext(os.path.basename(path))[0]
        problem = folder_name_problem(name)
        if problem:
            raise SpecError("name", f"the file's stem {problem}; set name:")
    _check_size(spec)
    base = base_text = None
    digest = hashlib.sha256(b"<embedded default>").hexdigest()
    if spec.base is not None:
        base = spec.base if os.path.isabs(spec.base) else os.path.join(os.path.dirname(os.path.abspath(path)),
                                                                       spec.base)
        base = os.path.normpath(base)
        base_text, raw = _read_text("base", base)
        digest = hashlib.sha256(raw).hexdigest()
        _check_base(base, base_text)
    loaded = LoadedSpec(spec, os.path.abspath(path), name, base, digest, base_text)
    check(loaded)
    return loaded


def _check_keys(spec: Spec) -> None:
    sections = [("overrides", spec.overrides), ("grid", spec.grid),
                ("draws.keys", spec.draws.keys if spec.draws else {})]
    seen: dict[str, str] = {}
    for where, keys in sections:
        for k in keys:
            loc = f"{where}.{k}"
            if not isinstance(k, str) or not re.fullmatch(_KEY, k):
                raise SpecError(loc, "expected a dotted configuration key (e.g. controller.tf)")
            if k in RESERVED_KEYS:
                raise SpecError(loc, f"set by epneu-sweep itself ({RESERVED_KEYS[k]})")
            if k in seen:
                raise SpecError(loc, f"also given in {seen[k]}.{k}")
            seen[k] = where
    params = set(spec.grid) | set(spec.draws.keys if spec.draws else ())
    for i, c in enumerate(spec.collected):
        if not re.fullmatch(_KEY, c.key) or c.key.split(".")[0] not in SUMMARY_SECTIONS:
            where = f"collect[{i}]" if i < len(spec.collect) else \
                f"bounds[{next(j for j, b in enumerate(spec.parsed_bounds) if b.key == c.key)}]"
            raise SpecError(where, f"{c.key!r} is not a key of the run summary (sections: "
                                   f"{', '.join(SUMMARY_SECTIONS)})")
        if c.key in params:
            raise SpecError(f"collect[{i}]", f"{c.key!r} is also a swept parameter")
    r = spec.report
    collected = {c.key for c in spec.collected}
    if r.metric and r.metric not in collected:
        raise SpecError("report.metric", f"{r.metric!r} is not collected (add it to collect)")
    if r.heatmap:
        for j, k in enumerate(r.heatmap):
            if k not in spec.grid:
                raise SpecError(f"report.heatmap[{j}]", f"{k!r} is not a grid key")
        if r.heatmap[0] == r.heatmap[1]:
            raise SpecError("report.heatmap", "name two different grid keys")
    if r.facet and (r.facet not in spec.grid or (r.heatmap and r.facet in r.heatmap)):
        raise SpecError("report.facet", f"{r.facet!r} is not a grid key outside the heatmap's two")


def check(ls: LoadedSpec) -> None:
    """Every key of the spec names a configuration key, and every grid value is a valid one:
    build the configuration (as epneu-run does) once per grid value, the other grid keys at
    their first value and each draw at its distribution's centre."""
    spec = ls.spec
    _check_keys(spec)
    over = list(spec.overrides.items())
    first = {k: grid_values(spec, k)[0][1] for k in spec.grid}
    centre = {k: d.centre() for k, d in (spec.draws.keys.items() if spec.draws else ())}

    def attempt(params: dict, blame: str):
        sets = to_sets(over) + to_sets(params.items())
        try:
            cfg = config_mod.load(ls.base, sets)
        except ConfigError as exc:
            owner = _owner(exc.key, spec)
            if owner is None or blame.startswith(owner + "["):
                owner = blame
            dotted = owner.split("[")[0]
            for prefix in ("overrides.", "grid.", "draws.keys."):
                if dotted.startswith(prefix):
                    dotted = dotted[len(prefix):]
            raise SpecError(owner, exc.problem if exc.key == dotted else f"{exc.key}: {exc.problem}") from None
        if cfg["loop"]["duration"] <= 0:
            raise SpecError(_owner("loop.duration", spec) or "base",
                            "loop.duration must be above 0 in a sweep (0 runs until signalled)")
        if cfg["hal"]["backend"] != "sim":
            raise SpecError(_owner("hal.backend", spec) or "base", "a sweep runs the sim backend only")

    attempt({**first, **centre}, "overrides")
    for k in spec.grid:
        for i, (_, v) in enumerate(grid_values(spec, k)[1:], start=1):
            attempt({**first, k: v, **centre}, f"grid.{k}[{i}]")


def _owner(cfg_key: str, spec: Spec) -> str | None:
    """The spec location that set ``cfg_key`` (or a section around it)."""
    for where, keys in (("overrides", spec.overrides), ("grid", spec.grid),
                        ("draws.keys", spec.draws.keys if spec.draws else {})):
        for k in keys:
            if cfg_key == k or cfg_key.startswith(k + ".") or cfg_key.startswith(k + "["):
                return f"{where}.{k}"
    return None


# --- expansion -------------------------------------------------------------------------------
def to_sets(items) -> list[str]:
    """(dotted key, value) -> ``--set`` strings (JSON is YAML: the same parse as the command line)."""
    return [f"{k}={json.dumps(v, allow_nan=False)}" for k, v in items]


def grid_values(spec: Spec, key: str) -> list[tuple[Any, Any]]:
    """[(label, value)]: the label is what the table shows (the value itself when scalar)."""
    vals = spec.grid[key]
    if isinstance(vals, dict):
        return [(str(label), v) for label, v in vals.items()]
    return [(_label(v), v) for v in vals]


def _label(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v, sort_keys=True)


@dataclass
class Run:
    index: int
    run_id: str
    params: dict[str, Any]          # dotted key -> value (what the run sets)
    labels: dict[str, Any]          # dotted key -> what the table shows
    draw: int | None = None
    sets: list[str] = field(default_factory=list)


def draw_samples(draws: Draws) -> list[dict[str, Any]]:
    """n samples; each key has its own stream from (seed, key): adding or removing a key does
    not change the others' draws."""
    import numpy as np

    cols = {}
    for k, d in draws.keys.items():
        rng = np.random.default_rng([draws.seed, zlib.crc32(k.encode())])
        cols[k] = d.sample(rng, draws.n)
    return [{k: cols[k][i] for k in draws.keys} for i in range(draws.n)]


def run_id(ls: LoadedSpec, params: dict, draw: int | None) -> str:
    """A stable id: the hash of what makes the run (base file's content, overrides, parameters)."""
    blob = json.dumps({"base": ls.base_digest, "overrides": ls.spec.overrides, "params": params, "draw": draw},
                      sort_keys=True, allow_nan=False, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def expand(ls: LoadedSpec) -> list[Run]:
    spec = ls.spec
    keys = list(spec.grid)
    axes = [grid_values(spec, k) for k in keys]
    samples = draw_samples(spec.draws) if spec.draws else [None]
    over = to_sets(spec.overrides.items())
    runs = []
    for combo in itertools.product(*axes):
        for j, sample in enumerate(samples):
            params = {k: v for k, (_, v) in zip(keys, combo)}
            labels = {k: lab for k, (lab, _) in zip(keys, combo)}
            draw = None
            if sample is not None:
                draw = j
                params.update(sample)
                labels.update({k: _label(v) for k, v in sample.items()})
            runs.append(Run(len(runs), run_id(ls, params, draw), params, labels, draw,
                            over + to_sets(params.items())))
    return runs

"""The sweep spec's schema: its keys, their types, bounds and defaults (pydantic v2), the
``bounds`` mini-language (:func:`parse_bound`), and the one-line error a validation problem
becomes (:class:`SpecError`, :func:`_first_error`).

Split from :mod:`epneu_rt.sweep.spec` (which reads a spec file, checks it against the base
configuration and expands it into runs, and re-exports these names) so that each reads on
its own: this module is the model, that one what is done with it.
"""
from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

from pydantic import (BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator)

# keys the sweep sets itself: every run is `epneu-run --fast`, recording only with keep_mcap
RESERVED_KEYS = {"loop.mode": "every run is simulated time (epneu-run --fast)",
                 "record.enabled": "set keep_mcap: true to keep each run's MCAP",
                 "record.path": "the sweep names each run's MCAP (out/mcap/RUN_ID.mcap)",
                 "record": "the sweep sets record.enabled and record.path",
                 "loop": "name the loop keys one by one (loop.duration, ...); loop.mode is the sweep's"}
SUMMARY_SECTIONS = ("design", "arming", "tracking", "control", "timing", "faults", "record", "backend",
                    "stop_reason", "build")
OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt,
       "==": operator.eq, "!=": operator.ne}
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_KEY = r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*"
_BOUND_RE = re.compile(rf"^\s*(?:({_NUM})\s*(<=|<)\s*)?({_KEY})\s*(<=|<|>=|>|==|!=)\s*({_NUM})\s*$")

#: runs a spec may expand to unless it says ``max_runs``, and the most it may say: the runs
#: are expanded in memory and handed to Dask as one graph before any runs (docs/sweeps.md:
#: "Limits" has the measured cost per run); a million runs took 4.5 GB before the first one
MAX_RUNS_DEFAULT = 10_000
MAX_RUNS_LIMIT = 100_000

class SpecError(Exception):
    """One line: ``KEY: problem``."""

    def __init__(self, key: str, problem: str):
        self.key, self.problem = key, problem
        super().__init__(f"{key}: {problem}" if key else problem)


# --- the schema ------------------------------------------------------------------------------
class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError(f"must be finite, got {v!r}")
    return v


class _Interval(_Model):
    """A distribution on [low, high]: both finite, high above low."""
    low: float
    high: float

    @model_validator(mode="after")
    def _order(self):
        _finite(self.low), _finite(self.high)
        if not self.high > self.low:
            raise ValueError(f"high ({self.high:g}) must be above low ({self.low:g})")
        return self


class Uniform(_Interval):
    dist: Literal["uniform"]

    def centre(self):
        return 0.5 * (self.low + self.high)

    def sample(self, rng, n):
        return [float(x) for x in rng.uniform(self.low, self.high, n)]


class Normal(_Model):
    dist: Literal["normal"]
    mean: float
    std: Annotated[float, Field(ge=0.0)]

    @model_validator(mode="after")
    def _fin(self):
        _finite(self.mean), _finite(self.std)
        return self

    def centre(self):
        return self.mean

    def sample(self, rng, n):
        return [float(x) for x in rng.normal(self.mean, self.std, n)]


class LogUniform(_Interval):
    dist: Literal["log-uniform"]
    low: Annotated[float, Field(gt=0.0)]

    def centre(self):
        return math.sqrt(self.low * self.high)

    def sample(self, rng, n):
        return [float(math.exp(x)) for x in rng.uniform(math.log(self.low), math.log(self.high), n)]


class Choice(_Model):
    dist: Literal["choice"]
    values: Annotated[list[Any], Field(min_length=1)]
    weights: list[Annotated[float, Field(ge=0.0)]] | None = None

    @model_validator(mode="after")
    def _weights(self):
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise ValueError(f"weights: {len(self.weights)} weights for {len(self.values)} values")
            if not sum(self.weights) > 0:
                raise ValueError("weights: must not all be zero")
        return self

    def centre(self):
        return self.values[0]

    def sample(self, rng, n):
        p = None if self.weights is None else [w / sum(self.weights) for w in self.weights]
        return [self.values[int(i)] for i in rng.choice(len(self.values), size=n, p=p)]


class Integers(_Model):
    """Whole numbers, uniform on [low, high] (both included): e.g. ``sensors.seed``."""
    dist: Literal["integers"]
    low: int
    high: int

    @model_validator(mode="after")
    def _order(self):
        if self.high < self.low:
            raise ValueError(f"high ({self.high}) must not be below low ({self.low})")
        return self

    def centre(self):
        return self.low

    def sample(self, rng, n):
        return [int(x) for x in rng.integers(self.low, self.high, n, endpoint=True)]


DIST_NAMES = ("uniform", "normal", "log-uniform", "choice", "integers")
Dist = Annotated[Union[Uniform, Normal, LogUniform, Choice, Integers], Field(discriminator="dist")]


class Draws(_Model):
    n: Annotated[int, Field(ge=1, le=10_000_000)]
    seed: Annotated[int, Field(ge=0)] = 0
    keys: Annotated[dict[str, Dist], Field(min_length=1)]


class Collect(_Model):
    key: str
    label: str | None = None
    scale: float = 1.0             # display only (table.md, figures): e.g. 1000 for mm
    format: str = ".4g"            # display only

    @field_validator("format")
    @classmethod
    def _fmt(cls, v):
        try:
            format(1.5, v)
        except ValueError:
            raise ValueError(f"not a number format: {v!r} (e.g. '.3f', '.4g')") from None
        return v

    @property
    def title(self):
        return self.label or self.key


class Report(_Model):
    metric: str | None = None            # worst/best rows and figures; default: the first bound's
    worst: Literal["max", "min"] | None = None   # default: from the bound (<= : the largest is worst)
    heatmap: Annotated[list[str], Field(min_length=2, max_length=2)] | None = None  # [x key, y key]
    facet: str | None = None             # one heatmap panel per value of this grid key
    rows: Annotated[int, Field(ge=1)] = 3  # worst and best rows printed


@dataclass(frozen=True)
class Bound:
    key: str
    op: str
    value: float
    lower: tuple[str, float] | None = None   # "lo <= key <= hi"

    def holds(self, x) -> bool:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            return False
        if self.lower is not None and not OPS[self.lower[0]](self.lower[1], x):
            return False
        return bool(OPS[self.op](x, self.value))

    def __str__(self):
        lo = f"{self.lower[1]:g} {self.lower[0]} " if self.lower else ""
        return f"{lo}{self.key} {self.op} {self.value:g}"


def parse_bound(text: str) -> Bound:
    m = _BOUND_RE.match(text) if isinstance(text, str) else None
    if not m:
        raise ValueError(f"cannot read {text!r}: expected 'summary.key OP number' (OP: <=, <, >=, >, ==, !=) "
                         "or 'low <= summary.key <= high'")
    lo, lo_op, key, op, value = m.groups()
    lower = None
    if lo is not None:
        if op not in ("<=", "<"):
            raise ValueError(f"cannot read {text!r}: a range is written 'low <= key <= high'")
        lower = (lo_op, float(lo))
    return Bound(key, op, float(value), lower)


class Spec(_Model):
    name: str | None = None
    description: str | None = None
    base: str | None = None
    overrides: dict[str, Any] = {}
    grid: dict[str, Any] = {}
    draws: Draws | None = None
    collect: Annotated[list[Union[str, Collect]], Field(min_length=1)]
    bounds: list[str] = []
    keep_mcap: bool = False
    report: Report = Report()
    max_runs: Annotated[int, Field(ge=1, le=MAX_RUNS_LIMIT)] = MAX_RUNS_DEFAULT

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        if v is not None:
            problem = folder_name_problem(v)
            if problem:
                raise ValueError(problem)
        return v

    @field_validator("grid", mode="before")
    @classmethod
    def _grid(cls, v):
        if v is None:
            return {}
        if not isinstance(v, dict):
            raise ValueError(f"expected a mapping of dotted keys to lists of values, got {_show(v)}")
        for k, vals in v.items():
            if isinstance(vals, list):
                if not vals:
                    raise _Located(f"grid.{k}", "expected a non-empty list of values")
            elif isinstance(vals, dict):
                if not vals:
                    raise _Located(f"grid.{k}", "expected a non-empty mapping of labels to values")
            else:
                raise _Located(f"grid.{k}", f"expected a list of values (or a mapping of labels to values), "
                                            f"got {_show(vals)}")
        return v

    @field_validator("overrides", mode="before")
    @classmethod
    def _overrides(cls, v):
        return {} if v is None else v

    @field_validator("bounds", mode="before")
    @classmethod
    def _bounds(cls, v):
        if v is None:
            return []
        if isinstance(v, str):
            v = [v]
        if isinstance(v, list):
            for i, b in enumerate(v):
                try:
                    parse_bound(b)
                except ValueError as exc:
                    raise _Located(f"bounds[{i}]", str(exc)) from None
        return v

    @field_validator("collect", mode="before")
    @classmethod
    def _collect(cls, v):
        if isinstance(v, str):
            v = [v]
        return v

    # --- derived ------------------------------------------------------------------------------
    @property
    def collected(self) -> list[Collect]:
        out, seen = [], set()
        for c in self.collect:
            c = Collect(key=c) if isinstance(c, str) else c
            if c.key not in seen:
                seen.add(c.key)
                out.append(c)
        for b in self.parsed_bounds:   # a bound's key is always collected
            if b.key not in seen:
                seen.add(b.key)
                out.append(Collect(key=b.key))
        return out

    @property
    def parsed_bounds(self) -> list[Bound]:
        return [parse_bound(b) for b in self.bounds]

    @property
    def report_metric(self) -> str:
        if self.report.metric:
            return self.report.metric
        return self.parsed_bounds[0].key if self.bounds else self.collected[0].key

    @property
    def worst_is_max(self) -> bool:
        if self.report.worst:
            return self.report.worst == "max"
        for b in self.parsed_bounds:
            if b.key == self.report_metric:
                return b.op in ("<=", "<")
        return True


class _Located(ValueError):
    """A validation problem whose key is known better than pydantic's location."""

    def __init__(self, key, problem):
        self.key, self.problem = key, problem
        super().__init__(f"@{key}@{problem}")


def _show(v) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _first_error(exc: ValidationError) -> SpecError:
    e = exc.errors(include_url=False)[0]
    loc = [p for p in e["loc"]]
    # a discriminated union puts the tag into the location: draws.keys.KEY.normal.std
    if len(loc) >= 4 and loc[:2] == ["draws", "keys"] or (len(loc) >= 4 and tuple(loc[:2]) == ("draws", "keys")):
        if loc[3] in DIST_NAMES:
            loc = loc[:3] + loc[4:]
    # str | Collect: pydantic tries each member; name the index, not the member
    if loc and loc[0] == "collect" and len(loc) >= 3 and loc[2] in ("str", "Collect"):
        loc = loc[:2] + loc[3:]
    key = ""
    for p in loc:
        key += f"[{p}]" if isinstance(p, int) else (f".{p}" if key else str(p))
    msg = e["msg"]
    typ = e["type"]
    ctx_err = (e.get("ctx") or {}).get("error")
    if isinstance(ctx_err, _Located):
        return SpecError(ctx_err.key, ctx_err.problem)
    if typ == "missing":
        msg = "missing (required)"
    elif typ == "extra_forbidden":
        msg = "unknown key"
    elif typ == "union_tag_invalid":
        msg = f"unknown distribution {_show(e['input'].get('dist') if isinstance(e['input'], dict) else e['input'])} " \
              f"(expected one of {', '.join(DIST_NAMES)})"
    elif typ == "union_tag_not_found":
        msg = f"missing 'dist' (one of {', '.join(DIST_NAMES)})"
    else:
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        elif "input" in e and not isinstance(e["input"], (dict, list)):
            msg = f"{msg[0].lower()}{msg[1:]}, got {_show(e['input'])}"
        else:
            msg = msg[0].lower() + msg[1:]
    if key == "collect" and typ == "too_short":
        msg = "name at least one summary key to collect (e.g. tracking.max_abs_sigma_after_tf)"
    return SpecError(key or "<spec>", msg)


def folder_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name the sweep's folder under ``runs/sweeps`` (one path component:
    no separator, not ``.`` or ``..``, no control character), or None."""
    if not name or len(name) > 128:
        return f"expected a folder name of 1 to 128 characters, got {_show(name)}"
    if "/" in name or "\\" in name or name in (".", "..") or any(ord(c) < 32 or ord(c) == 127 for c in name):
        return (f"{_show(name)} is not one folder name (no '/', '..' or control characters: the results go "
                "to runs/sweeps/NAME)")
    return None

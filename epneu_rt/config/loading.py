"""Defaults -> YAML file(s) -> ``--set`` overrides -> validation: the guarded YAML loader
(repeated keys, alias bombs, size), :func:`merge`, :func:`parse_set`, :func:`load`/:func:`build`/
:func:`validate`/:func:`replace`, and :func:`dump` (``--print-config``)."""
from __future__ import annotations

import copy
import os
import re
from collections.abc import Mapping
from typing import Any

import yaml
from pydantic import ValidationError

from ..errors import ConfigError
from .fields import _Section, as_dict
from .schema import DEFAULTS, Config
from .wording import _problems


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
        raise ConfigError.collect(_problems(exc, data, Config)) from None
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


def controller_plant(cfg: Mapping) -> dict:
    """The plant parameters the controller's model uses (plant + controller.model overrides)."""
    from ..control.model import controller_model_section

    return controller_model_section(cfg["plant"], cfg["controller"]["model"])


def dump(cfg: Mapping) -> str:
    """YAML of every key (``--print-config``)."""
    return yaml.safe_dump(as_dict(cfg), sort_keys=False)

"""A pydantic validation error -> one line per problem, ``(dotted.key, problem)`` pairs, as
:class:`~epneu_rt.errors.ConfigError` prints them; and the problems a section's own checks raise
(:func:`_check`)."""
from __future__ import annotations

import types
import typing
from typing import Annotated, Any, Union

from pydantic import BaseModel, ValidationError


def _show(v) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


class _Problems(ValueError):
    """Raised by a model validator: [(key relative to the model, problem), ...]."""

    def __init__(self, problems: list[tuple[str, str]]):
        self.problems = problems
        super().__init__("; ".join(f"{k}: {p}" for k, p in problems))


def _check(problems: list[tuple[str, str]]) -> None:
    if problems:
        raise _Problems(problems)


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


def _walk(loc, data, root):
    """(dotted key, the section class holding the last key, that section's data) for a
    pydantic error location in ``root`` (the model validated: :class:`Config`); the kinded
    unions' tags pydantic inserts are dropped."""
    key, ann, cur = "", root, data
    parent, parent_data = root, data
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


def _problems(exc: ValidationError, data: Any, root: type[BaseModel]) -> list[tuple[str, str]]:
    out = []
    for err in exc.errors():
        loc, typ, inp, ctx = err["loc"], err["type"], err.get("input"), err.get("ctx") or {}
        key, parent, pdata = _walk(loc, data, root)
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


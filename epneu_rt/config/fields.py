"""The schema's building blocks: the immutable containers (:class:`FrozenList`,
:class:`FrozenDict`), the section base (:class:`_Section`: frozen, typed and a read-only
mapping), the field types (``Num``, ``Pos``, ``Int(...)``, ``Vec(n)``, ``Kinded(...)``...) and
:func:`as_dict` (plain data of a config or a section)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Annotated, Any, Union

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field

from .wording import _check, _show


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


# --- plain data ------------------------------------------------------------------
def as_dict(cfg: Any) -> Any:
    """Plain, JSON-able data (dicts, lists, numbers, strings) of a config or a section;
    keys starting with ``_`` (``_base_dir``) are left out."""
    if isinstance(cfg, (_Section, Mapping)):
        return {str(k): as_dict(v) for k, v in cfg.items() if not str(k).startswith("_")}
    if isinstance(cfg, (list, tuple)):
        return [as_dict(v) for v in cfg]
    return cfg


"""The cycle message's binary encoding: a ROS 2 message definition (schema encoding
``ros2msg``) and its CDR serialisation (message encoding ``cdr``), built and read with numpy.

Why ros2msg/CDR (and not protobuf): a message of fixed-size primitive fields only
(float32, uint32, int64) serialises in CDR to a *fixed layout*: the 4-byte encapsulation
header (``00 01 00 00``: CDR, little-endian), then each field at the next offset aligned to
its size (alignment counted from the byte after the header), so every cycle message is the
same 76 bytes and a whole batch is one numpy structured array: written from the ring's
float64 rows by one cast per column, read back by ``np.frombuffer`` with no per-message
parsing. Foxglove decodes ros2msg/cdr natively (it is the ROS 2 bag format), so it plots every
field without plug-ins. Protobuf has variable-length varints and tags: no fixed layout, a
per-message encoder, and it needs the compiled ``FileDescriptorSet`` in the file.

The definition is generated from :data:`~epneu_rt.record.fields.MESSAGE_LAYOUT` (one
``type name`` line per stored field, its unit and meaning from
:data:`~epneu_rt.record.fields.CYCLE_FIELDS` as a comment), stored in the file as the
channel's schema, and the reader lays the numpy dtype out from the schema it finds in the
file (:func:`parse_definition`), not from the code's field list: a log stays readable when
fields are added later.

Field names: ROS 2 wants ``[a-z][a-z0-9_]*``, so four fields have another name in the message
(:data:`~epneu_rt.record.fields.CYCLE_MSG_NAMES`: ``p_P`` -> ``p_p``, ``p_N`` -> ``p_n``,
``u_P`` -> ``u_cmd_p``, ``u_N`` -> ``u_cmd_n``; ``u_n`` is the nominal part); the reader maps
them back, so a :class:`~epneu_rt.record.reader.CycleLog` has the code's names.

What is stored (:data:`~epneu_rt.record.fields.MESSAGE_LAYOUT`, the reasons in
epneu_rt/record/fields.py): the signals as float32 (the loop's float64 rounded to nearest; NaN
and inf kept), ``compute_us``/``wakeup_us`` as uint32 whole microseconds (rounded, clamped at
0 and 2^32 - 1), ``flags`` uint32, ``seq`` int64 (NaN stored as -1: never produced by the
loop). Float32 fields named in a ``# @significant_bits <field> <bits>`` line are then rounded
to that many significant bits (:data:`~epneu_rt.record.fields.CYCLE_SIGNIFICANT_BITS`; the
values stay ordinary float32, so every reader reads them as they are). The row fields that follow exactly from the rest are not stored: the definition names
each with its rule in a comment line, ``# @derived <field> <rule>: <what it is>``
(:data:`DERIVED`), and :meth:`CycleEncoding.decode` rebuilds them, so a decoded row has every
field of the loop's row. ``t`` comes from the message's log time. Logs written with the former
all-float64 layout (every field stored, no derived line) read as before, bit for bit.
"""
from __future__ import annotations

import re
from typing import Iterable, Sequence

import numpy as np

from .fields import (CYCLE_FIELDS, CYCLE_MSG_NAMES, CYCLE_SIGNIFICANT_BITS, FIELD_NAMES, FLAG_FAULTED,
                     FLAG_SAFE_STOP, MESSAGE_LAYOUT)

_FROM_MSG = {v: k for k, v in CYCLE_MSG_NAMES.items()}

__all__ = ["SCHEMA_NAME", "SCHEMA_ENCODING", "MESSAGE_ENCODING", "ENCAPSULATION", "CycleEncoding",
           "DERIVED", "definition", "parse_definition", "parse_derived", "parse_significant_bits",
           "round_significant_bits", "payload_dtype"]

SCHEMA_NAME = "epneu_rt/msg/Cycle"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
#: CDR encapsulation header: representation identifier CDR_LE (0x0001), options 0
ENCAPSULATION = b"\x00\x01\x00\x00"
_HEADER_VALUE = int.from_bytes(ENCAPSULATION, "little")

#: ROS 2 primitive -> numpy little-endian type (fixed-size primitives only)
PRIMITIVES = {"float64": "<f8", "float32": "<f4", "int64": "<i8", "uint64": "<u8", "int32": "<i4",
              "uint32": "<u4", "int16": "<i2", "uint16": "<u2", "int8": "i1", "uint8": "u1",
              "byte": "u1", "char": "u1", "bool": "u1"}
_INT_KINDS = "iub"


#: the rules of the derived fields: rule -> (the stored fields it reads, what it is)
DERIVED: dict[str, tuple[tuple[str, ...], str]] = {
    "log_time": ((), "the message's log time (ns) / 1e9: loop time, s"),
    "applied_u_P": (("u_P", "flags"), "u_cmd_p, or 0 in the safe state (flags faulted or safe_stop)"),
    "mirrored_u_P": (("u_P", "flags"), "-u_cmd_p, or u_cmd_p in the safe state (both at the safe value)"),
    "negated_delta_hat": (("delta_hat",), "-delta_hat (eq. 15)"),
}
_SAFE_FLAGS = FLAG_FAULTED | FLAG_SAFE_STOP


def definition(layout: tuple | None = None, fields: Sequence[tuple[str, str, str]] = CYCLE_FIELDS,
               significant_bits: dict[str, int] | None = None) -> str:
    """The ROS 2 ``.msg`` text of a cycle message: one ``type name  # description`` per stored
    field, then one ``# @derived field rule: ...`` line per derived one and one ``#
    @significant_bits field bits: ...`` line per float32 field stored with fewer bits.
    ``layout``: ``(stored, derived)`` as :data:`~epneu_rt.record.fields.MESSAGE_LAYOUT` (the
    default); ``significant_bits``: field -> bits (default
    :data:`~epneu_rt.record.fields.CYCLE_SIGNIFICANT_BITS`, for the float32 fields it names)."""
    stored, derived = MESSAGE_LAYOUT if layout is None else layout
    if significant_bits is None:
        significant_bits = CYCLE_SIGNIFICANT_BITS
    desc = {name: d for name, _json_type, d in fields}
    lines = ["# One control cycle of epneu-rt (epneu_rt/record/fields.py); CDR little-endian."]
    for name, typ in stored:
        note = " (whole us, rounded)" if typ == "uint32" and name.endswith("_us") else ""
        lines.append(f"{typ} {CYCLE_MSG_NAMES.get(name, name)}  # {desc.get(name, '')}{note}")
    for name, rule in derived.items():
        if rule not in DERIVED:
            raise ValueError(f"no derivation rule {rule!r}")
        lines.append(f"# @derived {name} {rule}: {DERIVED[rule][1]}")
    for name, typ in stored:
        bits = significant_bits.get(name)
        if bits is not None and not 1 <= bits <= 24:
            raise ValueError(f"significant bits of {name!r} must be 1..24, got {bits!r}")
        if typ == "float32" and bits is not None and bits < 24:
            lines.append(f"# @significant_bits {CYCLE_MSG_NAMES.get(name, name)} {bits}: the value rounded to "
                         f"{bits} significant bits, relative error <= 2^-{bits}")
    return "\n".join(lines) + "\n"


_LINE = re.compile(r"^\s*([A-Za-z][A-Za-z0-9_/]*)\s+([A-Za-z][A-Za-z0-9_]*)\s*$")


def parse_definition(text: str) -> list[tuple[str, str]]:
    """``[(name, ros type), ...]`` of a definition made of fixed-size primitive fields only.
    Raises ``ValueError`` for anything else (arrays, strings, nested types, constants)."""
    out = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("==="):          # a dependency section: not one of ours
            raise ValueError("nested message definitions are not supported")
        m = _LINE.match(line)
        if not m or m.group(1) not in PRIMITIVES:
            raise ValueError(f"unsupported field in the cycle schema: {line!r}")
        out.append((m.group(2), m.group(1)))
    if not out:
        raise ValueError("empty cycle schema")
    return out


_DERIVED_LINE = re.compile(r"^\s*#\s*@derived\s+([A-Za-z][A-Za-z0-9_]*)\s+([A-Za-z][A-Za-z0-9_]*)\b")


def parse_derived(text: str) -> dict[str, str]:
    """``{field: rule}`` of a definition's ``# @derived`` lines (none in a former log)."""
    out = {}
    for raw in text.splitlines():
        m = _DERIVED_LINE.match(raw)
        if m:
            if m.group(2) not in DERIVED:
                raise ValueError(f"derived field {m.group(1)!r}: unknown rule {m.group(2)!r}")
            out[m.group(1)] = m.group(2)
    return out


_BITS_LINE = re.compile(r"^\s*#\s*@significant_bits\s+([A-Za-z][A-Za-z0-9_]*)\s+(\d+)\b")


def parse_significant_bits(text: str) -> dict[str, int]:
    """``{message field: bits}`` of a definition's ``# @significant_bits`` lines (none: every
    bit of each field is kept, as in the logs written before them)."""
    out = {}
    for raw in text.splitlines():
        m = _BITS_LINE.match(raw)
        if m:
            bits = int(m.group(2))
            if not 1 <= bits <= 24:
                raise ValueError(f"significant bits of {m.group(1)!r} must be 1..24, got {bits}")
            out[m.group(1)] = bits
    return out


def round_significant_bits(x: np.ndarray, bits: int) -> np.ndarray:
    """float64 values -> float32 values of ``bits`` (<= 24) significant bits: one rounding, to
    nearest even, on the float64 bit pattern (the carry into the exponent is the right result),
    so the relative error is at most 2^-bits; then exact as float32 (a value that rounds
    beyond float32's range becomes +-inf, as in a plain cast). NaN and inf are kept."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    drop = 53 - bits
    u = x.view(np.uint64)
    half = np.uint64((1 << (drop - 1)) - 1)
    keep = np.uint64((0xFFFFFFFFFFFFFFFF << drop) & 0xFFFFFFFFFFFFFFFF)
    r = ((u + half + ((u >> np.uint64(drop)) & np.uint64(1))) & keep).view(np.float64)
    with np.errstate(over="ignore"):
        return np.where(np.isfinite(x), r, x).astype(np.float32)


def payload_dtype(fields: Iterable[tuple[str, str]]) -> np.dtype:
    """numpy dtype of one CDR message: ``_cdr`` (the encapsulation header, u4) then the fields
    at their CDR offsets (each aligned to its size, counted from the end of the header)."""
    names, formats, offsets = ["_cdr"], ["<u4"], [0]
    pos = 0
    for name, typ in fields:
        dt = np.dtype(PRIMITIVES[typ])
        pos = -(-pos // dt.itemsize) * dt.itemsize
        names.append(name)
        formats.append(dt)
        offsets.append(4 + pos)
        pos += dt.itemsize
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 4 + pos})


class CycleEncoding:
    """Rows (float64, the loop's fields) <-> CDR cycle messages, in batches.

    ``schema_name``, ``schema_encoding``, ``schema_data`` (bytes) and ``message_encoding``
    are what an MCAP channel (or a live-view channel) declares; :meth:`encode` gives the
    messages of a batch as one structured array (``.tobytes()``: the messages back to back,
    :attr:`size` bytes each; :meth:`message_bytes`: one ``bytes`` per message).
    :attr:`names`: the fields of a decoded row (stored and derived, in the loop's order);
    :attr:`stored`: those in the message, :attr:`derived`: field -> rule."""

    schema_name = SCHEMA_NAME
    schema_encoding = SCHEMA_ENCODING
    message_encoding = MESSAGE_ENCODING

    def __init__(self, layout: tuple | None = None, *, text: str | None = None):
        """From a layout (``(stored, derived)``, default
        :data:`~epneu_rt.record.fields.MESSAGE_LAYOUT`), or (``text``) from a definition read
        from a file."""
        if text is None:
            text = definition(layout)
        self.text = text
        self.schema_data = text.encode()
        self.fields = parse_definition(text)
        self.msg_names = tuple(n for n, _ in self.fields)
        self.stored = tuple(_FROM_MSG.get(n, n) for n in self.msg_names)
        self.derived = parse_derived(text)
        bits = parse_significant_bits(text)
        if (len(set(self.msg_names)) != len(self.msg_names) or len(set(self.stored)) != len(self.stored)
                or set(self.derived) & set(self.stored)):
            raise ValueError("duplicate field names in the cycle schema")
        for name, rule in self.derived.items():
            missing = [f for f in DERIVED[rule][0] if f not in self.stored]
            if missing:
                raise ValueError(f"derived field {name!r} ({rule}) needs {', '.join(missing)}, not stored")
        known = set(self.stored) | set(self.derived)
        #: the fields of a decoded row: the loop's, in its order, then any others (a newer log's)
        self.names = tuple(n for n in FIELD_NAMES if n in known) + tuple(
            n for n in (*self.stored, *self.derived) if n not in FIELD_NAMES)
        self._msg = dict(zip(self.stored, self.msg_names))
        types = dict(self.fields)
        for msg in bits:
            if types.get(msg) != "float32":
                raise ValueError(f"@significant_bits for {msg!r}: only a stored float32 field can have them")
        #: stored field (the code's name) -> significant bits, where fewer than float32's 24
        self.significant_bits = {_FROM_MSG.get(m, m): b for m, b in bits.items() if b < 24}
        self.dtype = payload_dtype(self.fields)
        self.size = self.dtype.itemsize
        self._src_cache: dict = {}

    def _sources(self, row_names: tuple) -> list:
        """(message field, row column, integer range or None, significant bits or None) of each
        stored field."""
        got = self._src_cache.get(row_names)
        if got is None:
            missing = [n for n in self.stored if n not in row_names]
            if missing:
                raise ValueError(f"the rows have no field {missing[0]!r} (the cycle message stores it)")
            got = []
            for name in self.stored:
                msg = self._msg[name]
                dt = self.dtype[msg]
                rng = None
                if dt.kind in _INT_KINDS:     # as floats that cast back in range (int64's max does not)
                    info = np.iinfo(dt)
                    rng = (float(info.min), float(np.nextafter(float(info.max), 0.0)) if info.max >= 2 ** 53
                           else float(info.max))
                got.append((msg, row_names.index(name), rng, self.significant_bits.get(name)))
            self._src_cache[row_names] = got
        return got

    def encode(self, rows: np.ndarray, row_names: Sequence[str] = FIELD_NAMES) -> np.ndarray:
        """``rows``: float array ``(n, len(row_names))`` -> structured array ``(n,)``."""
        rows = np.asarray(rows, dtype=np.float64)
        out = np.zeros(rows.shape[0], self.dtype)    # zeros: the alignment padding is defined
        out["_cdr"] = _HEADER_VALUE
        with np.errstate(over="ignore", invalid="ignore"):
            for msg, j, rng, bits in self._sources(tuple(row_names)):
                col = rows[:, j]
                if rng is None:
                    if bits is None:
                        out[msg] = col                # float64 -> float32: rounded to nearest
                    else:                             # then to its significant bits
                        out[msg] = round_significant_bits(col, bits)
                    continue
                # integers: rounded, clamped to the type; NaN (never produced) -> -1 or 0
                v = np.clip(np.rint(col), rng[0], rng[1])
                bad = ~np.isfinite(col)
                if bad.any():
                    v[bad] = -1.0 if rng[0] < 0 else 0.0
                out[msg] = v
        return out

    def encode_row(self, row: Sequence[float], row_names: Sequence[str] = FIELD_NAMES) -> bytes:
        """One message (for a caller with a single row)."""
        return self.encode(np.asarray(row, dtype=np.float64).reshape(1, -1), row_names).tobytes()

    @staticmethod
    def message_bytes(messages: np.ndarray) -> list[bytes]:
        """One ``bytes`` per message of an :meth:`encode` result."""
        blob = memoryview(messages.tobytes())
        size = messages.dtype.itemsize
        return [bytes(blob[i:i + size]) for i in range(0, len(blob), size)]

    def check(self, messages: np.ndarray) -> None:
        """Raise ``ValueError`` unless every message carries the little-endian CDR header."""
        if messages.size and not np.all(messages["_cdr"] == _HEADER_VALUE):
            bad = int(messages["_cdr"][messages["_cdr"] != _HEADER_VALUE][0])
            raise ValueError(f"cycle message with CDR encapsulation {bad.to_bytes(4, 'little').hex()} "
                             f"(only little-endian CDR, {ENCAPSULATION.hex()}, is read)")

    def decode(self, messages: np.ndarray, columns: Sequence[str] | None = None,
               log_time_ns: np.ndarray | None = None) -> np.ndarray:
        """Structured messages ``(n,)`` -> float64 ``(n, len(columns or names))``; ``columns``
        by the code's names; derived ones rebuilt (``t`` needs the messages' ``log_time_ns``)."""
        self.check(messages)
        cols = self.names if columns is None else columns
        out = np.empty((messages.shape[0], len(cols)), dtype=np.float64)
        for j, name in enumerate(cols):
            msg = self._msg.get(name)
            if msg is not None:
                out[:, j] = messages[msg]
            else:
                out[:, j] = self._derive(name, messages, log_time_ns)
        return out

    def _derive(self, name: str, messages: np.ndarray, log_time_ns) -> np.ndarray:
        rule = self.derived.get(name)
        if rule is None:
            raise KeyError(f"no field {name!r} in this cycle message (fields: {', '.join(self.names)})")
        if rule == "log_time":
            if log_time_ns is None:
                raise ValueError(f"derived field {name!r} needs the messages' log times")
            return np.asarray(log_time_ns, dtype=np.uint64) / 1e9
        if rule == "negated_delta_hat":
            return -messages[self._msg["delta_hat"]].astype(np.float64)
        u_P = messages[self._msg["u_P"]].astype(np.float64)
        safe = (messages[self._msg["flags"]].astype(np.uint64) & _SAFE_FLAGS) != 0
        if rule == "applied_u_P":
            return np.where(safe, 0.0, u_P)
        return np.where(safe, u_P, -u_P)        # mirrored_u_P

    def from_bytes(self, blob: bytes) -> np.ndarray:
        """Messages back to back (each :attr:`size` bytes) -> structured array."""
        if len(blob) % self.size:
            raise ValueError(f"cycle messages of {len(blob)} bytes are not a whole number of {self.size}-byte messages")
        return np.frombuffer(blob, dtype=self.dtype)

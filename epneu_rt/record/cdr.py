"""The cycle message's binary encoding: a ROS 2 message definition (schema encoding
``ros2msg``) and its CDR serialisation (message encoding ``cdr``), built and read with numpy.

Why ros2msg/CDR (and not protobuf): a message of fixed-size primitive fields only
(float64, int64, uint32) serialises in CDR to a *fixed layout*: the 4-byte encapsulation
header (``00 01 00 00``: CDR, little-endian), then each field at the next offset aligned to
its size (alignment counted from the byte after the header), so every cycle message is the
same 172 bytes and a whole batch is one numpy structured array: written from the ring's
float64 rows by one cast per column, read back by ``np.frombuffer`` with no per-message
parsing. Foxglove decodes ros2msg/cdr natively (it is the ROS 2 bag format), so it plots every
field without plug-ins. Protobuf has variable-length varints and tags: no fixed layout, a
per-message encoder, and it needs the compiled ``FileDescriptorSet`` in the file.

The definition is generated from :data:`~epneu_rt.record.fields.CYCLE_FIELDS` and
:data:`~epneu_rt.record.fields.CYCLE_TYPES` (one ``type name`` line per field, its unit and
meaning as a comment), stored in the file as the channel's schema, and the reader lays the
numpy dtype out from the schema it finds in the file (:func:`parse_definition`), not from
the code's field list: a log stays readable when fields are added later.

Field names: ROS 2 wants ``[a-z][a-z0-9_]*``, so four fields have another name in the message
(:data:`~epneu_rt.record.fields.CYCLE_MSG_NAMES`: ``p_P`` -> ``p_p``, ``p_N`` -> ``p_n``,
``u_P`` -> ``u_cmd_p``, ``u_N`` -> ``u_cmd_n``; ``u_n`` is the nominal part); the reader maps
them back, so a :class:`~epneu_rt.record.reader.CycleLog` has the code's names.

Values are stored exactly: float64 fields bit for bit (NaN and inf included), ``seq`` as
int64 (a NaN would be stored as -1: never produced by the loop), ``flags`` as uint32.
"""
from __future__ import annotations

import re
from typing import Iterable, Sequence

import numpy as np

from .fields import CYCLE_FIELDS, CYCLE_MSG_NAMES, CYCLE_TYPES

_FROM_MSG = {v: k for k, v in CYCLE_MSG_NAMES.items()}

__all__ = ["SCHEMA_NAME", "SCHEMA_ENCODING", "MESSAGE_ENCODING", "ENCAPSULATION", "CycleEncoding",
           "definition", "parse_definition", "payload_dtype"]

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


def definition(fields: Sequence[tuple[str, str, str]] = CYCLE_FIELDS,
               types: dict[str, str] | None = None) -> str:
    """The ROS 2 ``.msg`` text of a cycle message: one ``type name  # description`` per field."""
    types = CYCLE_TYPES if types is None else types
    lines = ["# One control cycle of epneu-rt (epneu_rt/record/fields.py); CDR little-endian."]
    for name, _json_type, desc in fields:
        lines.append(f"{types.get(name, 'float64')} {CYCLE_MSG_NAMES.get(name, name)}  # {desc}")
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
    """Rows (float64, one column per field) <-> CDR cycle messages, in batches.

    ``schema_name``, ``schema_encoding``, ``schema_data`` (bytes) and ``message_encoding``
    are what an MCAP channel (or a live-view channel) declares; :meth:`encode` gives the
    messages of a batch as one structured array (``.tobytes()``: the messages back to back,
    :attr:`size` bytes each; :meth:`message_bytes`: one ``bytes`` per message)."""

    schema_name = SCHEMA_NAME
    schema_encoding = SCHEMA_ENCODING
    message_encoding = MESSAGE_ENCODING

    def __init__(self, fields: Sequence[tuple[str, str, str]] = CYCLE_FIELDS,
                 types: dict[str, str] | None = None, *, text: str | None = None):
        """From the code's field list, or (``text``) from a definition read from a file."""
        if text is None:
            text = definition(fields, types)
        self.text = text
        self.schema_data = text.encode()
        self.fields = parse_definition(text)
        self.msg_names = tuple(n for n, _ in self.fields)
        #: the fields' names in the code (and in a CycleLog), in message order
        self.names = tuple(_FROM_MSG.get(n, n) for n in self.msg_names)
        if len(set(self.msg_names)) != len(self.msg_names) or len(set(self.names)) != len(self.names):
            raise ValueError("duplicate field names in the cycle schema")
        self._msg = dict(zip(self.names, self.msg_names))
        self.dtype = payload_dtype(self.fields)
        self.size = self.dtype.itemsize
        self._int = [(i, n) for i, n in enumerate(self.msg_names) if self.dtype[n].kind in _INT_KINDS]

    def encode(self, rows: np.ndarray) -> np.ndarray:
        """``rows``: float array ``(n, len(names))`` in field order -> structured array ``(n,)``."""
        rows = np.asarray(rows, dtype=np.float64)
        out = np.zeros(rows.shape[0], self.dtype)    # zeros: the alignment padding is defined
        out["_cdr"] = _HEADER_VALUE
        for i, name in enumerate(self.msg_names):
            out[name] = rows[:, i]
        for i, name in self._int:                     # NaN/inf cannot be cast to an integer
            col = rows[:, i]
            bad = ~np.isfinite(col)
            if bad.any():
                out[name][bad] = -1 if self.dtype[name].kind == "i" else 0
        return out

    def encode_row(self, row: Sequence[float]) -> bytes:
        """One message (for a caller with a single row)."""
        return self.encode(np.asarray(row, dtype=np.float64).reshape(1, -1)).tobytes()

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

    def decode(self, messages: np.ndarray, columns: Sequence[str] | None = None) -> np.ndarray:
        """Structured messages ``(n,)`` -> float64 ``(n, len(columns or names))``; ``columns``
        by the code's names."""
        self.check(messages)
        cols = self.names if columns is None else columns
        out = np.empty((messages.shape[0], len(cols)), dtype=np.float64)
        for j, name in enumerate(cols):
            out[:, j] = messages[self._msg[name]]
        return out

    def from_bytes(self, blob: bytes) -> np.ndarray:
        """Messages back to back (each :attr:`size` bytes) -> structured array."""
        if len(blob) % self.size:
            raise ValueError(f"cycle messages of {len(blob)} bytes are not a whole number of {self.size}-byte messages")
        return np.frombuffer(blob, dtype=self.dtype)

"""Reading cycle logs back: :func:`read_cycles` -> :class:`CycleLog`.

Tolerant: a log whose writer was killed has no summary or footer and ends in a partial
record. ``mcap``'s seeking reader (``make_reader(...).iter_messages()``) gives up on such a
file at once, so the reader streams it record by record with ``mcap.stream_reader.StreamReader``,
which yields everything before the cut and then raises: the messages of every complete chunk
are kept and the log says ``truncated=True``.

Rotated sets (``run.mcap``, ``run.001.mcap``, ...) are stitched, keeping only the siblings
that carry the first file's ``run_id`` (stale files of an earlier, longer run are ignored).
"""
from __future__ import annotations

import dataclasses
import json
import os
from operator import itemgetter
from typing import Any, Iterable

from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader

from .fields import CYCLE_TOPIC, FAULT_TOPIC, FIELD_NAMES
from .ring import rotated_name

__all__ = ["CycleLog", "read_cycles"]

#: cycle messages JSON-decoded per ``json.loads`` call, joined into one array literal
_DECODE_BATCH = 20000


@dataclasses.dataclass
class CycleLog:
    """A cycle log read back. ``data[:, i]`` is field ``names[i]``; NaN where null."""

    names: tuple
    data: Any                       # numpy float array (n, len(names))
    metadata: dict
    faults: list
    truncated: bool
    files: list = dataclasses.field(default_factory=list)

    def column(self, name: str):
        try:
            return self.data[:, self.names.index(name)]
        except ValueError:
            raise KeyError(f"no field {name!r} in this log (fields: {', '.join(self.names)})") from None

    def __len__(self) -> int:
        return int(self.data.shape[0])


def _rotated_set(first: str) -> list[str]:
    files = [first]
    i = 1
    while os.path.exists(rotated_name(first, i)):
        files.append(rotated_name(first, i))
        i += 1
    return files


_MAGIC = b"\x89MCAP0\r\n"


def _ends_with_magic(fh) -> bool:
    try:
        fh.seek(-len(_MAGIC), os.SEEK_END)
        return fh.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def _read_one(path: str):
    """-> (metadata, cycle message data list, faults, truncated)."""
    topics: dict[int, str] = {}
    meta: dict[str, dict] = {}
    cycles: list[bytes] = []
    faults: list[dict] = []
    truncated = True
    with open(path, "rb") as fh:
        reader = StreamReader(fh, record_size_limit=1 << 31, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Message):
                    topic = topics.get(rec.channel_id)
                    if topic == CYCLE_TOPIC:
                        cycles.append(rec.data)
                    elif topic == FAULT_TOPIC:
                        try:
                            faults.append(json.loads(rec.data))
                        except ValueError:
                            pass
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Metadata):
                    decoded = {}
                    for k, v in rec.metadata.items():
                        try:
                            decoded[k] = json.loads(v)
                        except ValueError:
                            decoded[k] = v
                    meta.setdefault(rec.name, decoded)
                elif isinstance(rec, Footer):
                    truncated = False
        except CRCValidationError as exc:   # a flipped bit is not a cut: never read it as data
            raise ValueError(f"{path}: corrupt ({exc})") from exc
        except Exception as exc:  # a cut file ends with EndOfFile / a short record
            if _ends_with_magic(fh):   # the writer closed it: a read error inside is damage, not a cut
                raise ValueError(f"{path}: corrupt ({type(exc).__name__}: {exc})") from exc
            if not meta and not cycles and not topics:
                raise ValueError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
            truncated = True
    return meta, cycles, faults, truncated


def read_cycles(path: "str | os.PathLike | Iterable[str]") -> CycleLog:
    """Read a cycle log: one file, the first file of a rotated set, or a list of files.

    Tolerant: a file cut short (killed writer) yields the messages of its complete chunks and
    ``truncated=True``. Raises ``FileNotFoundError`` for a missing file and ``ValueError``
    for a file that is not MCAP at all."""
    import numpy as np  # here, not at the top: the writer process imports this package too
    if isinstance(path, (str, os.PathLike)):
        first = os.fspath(path)
        if not os.path.exists(first):
            raise FileNotFoundError(first)
        files = _rotated_set(first)
        explicit = False
    else:
        files = [os.fspath(p) for p in path]
        if not files:
            raise ValueError("read_cycles: empty list of files")
        explicit = True
    metadata: dict = {}
    blobs: list[bytes] = []
    faults: list = []
    truncated = False
    used: list[str] = []
    run_id = None
    for i, f in enumerate(files):
        meta, cycles, fl, trunc = _read_one(f)
        rid = meta.get("recording", {}).get("run_id")
        if i == 0:
            run_id = rid
        elif not explicit and rid != run_id:
            break          # a stale sibling of an earlier run
        for k, v in meta.items():
            metadata.setdefault(k, v)
        blobs.extend(cycles)
        faults.extend(fl)
        truncated = truncated or trunc
        used.append(f)
    if "recording" not in metadata:
        raise ValueError(f"{files[0]}: not an epneu-rt log (no 'recording' metadata; written by another tool?)")
    names = tuple(metadata.get("recording", {}).get("fields") or FIELD_NAMES)
    rows = []
    get = itemgetter(*names)
    for i in range(0, len(blobs), _DECODE_BATCH):
        decoded = json.loads(b"[" + b",".join(blobs[i:i + _DECODE_BATCH]) + b"]")
        for j, d in enumerate(decoded):
            if not isinstance(d, dict):
                raise ValueError(f"{files[0]}: cycle message {i + j} is a JSON {type(d).__name__}, not an object")
            try:
                rows.append(get(d))
            except KeyError:
                rows.append(tuple(d.get(n) for n in names))
    data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    for fault in faults:
        if isinstance(fault, dict) and fault.get("t") is None:
            fault["t"] = float("nan")
    return CycleLog(names=names, data=data, metadata=metadata, faults=faults,
                    truncated=truncated, files=used)

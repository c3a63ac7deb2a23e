"""Reading cycle logs back, in bounded memory: :func:`open_cycles` -> :class:`CycleStream`
(one pass, batch by batch), or :func:`read_cycles` -> :class:`CycleLog` (all rows in memory).

Formats: the binary log (cycle messages ``cdr`` with a ``ros2msg`` schema,
:mod:`epneu_rt.record.cdr`) and the JSON log written before it (one ``json`` message per
cycle). For the binary log the numpy layout comes from the schema stored in the file, and a
chunk of fixed-size cycle messages is decoded by one ``np.frombuffer``; anything else in a
chunk (faults, the JSON log's messages, schemas and channels inside chunks) goes through a
record-by-record walk.

Streaming: records come from ``mcap.stream_reader.StreamReader`` (``emit_chunks``: a chunk at
a time, never the file), with the index records it would parse entry by entry skipped
unparsed. Memory is one chunk plus the batch being handed out, on any log length.

Integrity: chunk CRCs (of the uncompressed records) are checked here, the data section CRC
(when the writer stored one) and the record framing by ``StreamReader``: a flipped bit is
reported as ``corrupt``, never read as data. A file cut short (killed writer: no summary or
footer, a partial record at the end) yields the messages of its complete chunks and
``truncated=True``; a file that ends with the MCAP magic (closed by its writer) but fails to
read is damage, not a cut. A file without the ``recording`` metadata is another tool's:
refused.

Rotated sets (``run.mcap``, ``run.001.mcap``, ...) are stitched, keeping only the siblings
that carry the first file's ``run_id`` (stale files of an earlier, longer run are ignored).
"""
from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import zlib
from operator import itemgetter
from typing import Any, Iterable, Iterator, Sequence

from mcap.opcode import Opcode
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from .fields import CYCLE_TOPIC, FAULT_TOPIC, FIELD_NAMES
from .naming import rotated_name

__all__ = ["CycleLog", "CycleStream", "open_cycles", "read_cycles"]

#: rows per batch handed out by :meth:`CycleStream.batches` (at least; a chunk is not split)
BATCH_ROWS = 65536
_MAGIC = b"\x89MCAP0\r\n"
_REC_HDR = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<HIQQ")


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


def _ends_with_magic(fh) -> bool:
    try:
        fh.seek(-len(_MAGIC), os.SEEK_END)
        return fh.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


class _Records(StreamReader):
    """``StreamReader`` that skips (reads past, unparsed) the records a reader of the data
    never needs: ``MessageIndex`` (parsed entry by entry in Python otherwise: ~16 per cycle
    message), the summary's indexes, attachments."""

    _SKIP = frozenset((Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX,
                       Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET, Opcode.STATISTICS))

    def _read_record(self, opcode, length):
        if opcode in self._SKIP:
            return None          # StreamReader reads the record's bytes as padding
        return super()._read_record(opcode, length)


_CUT = object()


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard
        return zstandard.decompress(chunk.data, chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame
        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return chunk.data
    raise ValueError(f"unsupported chunk compression {chunk.compression!r}")


class _File:
    """One MCAP file of a log, read once: :meth:`head` (records up to the first chunk or
    message), then :meth:`rows` (float arrays, one per chunk)."""

    def __init__(self, path: str, metadata: dict):
        self.path = path
        self.metadata = metadata          # shared with the stream: first value of a name wins
        self.own_meta: dict[str, dict] = {}
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.faults: list = []
        self.truncated = True
        self.cycles = 0
        self._codec: dict[int, Any] = {}  # channel id -> CycleEncoding | "json"
        self._fh = open(path, "rb")
        self._closed = _ends_with_magic(self._fh)
        self._fh.seek(0)
        self._it = self._records()
        self._stash = []

    def close(self) -> None:
        self._fh.close()

    # -- records, with the errors told apart ---------------------------------------------
    def _corrupt(self, why) -> ValueError:
        return ValueError(f"{self.path}: corrupt ({why})")

    def _records(self):
        it = _Records(self._fh, emit_chunks=True, validate_crcs=True, record_size_limit=1 << 31).records
        n = 0
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except CRCValidationError as exc:   # a flipped bit is not a cut: never read it as data
                raise self._corrupt(exc) from exc
            except Exception as exc:  # a cut file ends with EndOfFile / a short record
                if self._closed:      # the writer closed it: a read error inside is damage, not a cut
                    raise self._corrupt(f"{type(exc).__name__}: {exc}") from exc
                if n == 0:
                    raise ValueError(f"{self.path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
                return
            n += 1
            yield rec

    def _note(self, rec) -> bool:
        """Bookkeeping records; True if ``rec`` was one."""
        if isinstance(rec, Metadata):
            decoded = {}
            for k, v in rec.metadata.items():
                try:
                    decoded[k] = json.loads(v)
                except ValueError:
                    decoded[k] = v
            self.own_meta.setdefault(rec.name, decoded)
            self.metadata.setdefault(rec.name, decoded)
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Footer):
            self.truncated = False
        elif not isinstance(rec, (Chunk, Message)):
            pass                    # Header, DataEnd, ...
        else:
            return False
        return True

    def head(self) -> None:
        for rec in self._it:
            if not self._note(rec):
                self._stash.append(rec)
                return

    # -- cycle channels ------------------------------------------------------------------
    def codec(self, channel_id: int):
        """CycleEncoding (binary), "json", or None for a channel that is not the cycles'."""
        if channel_id in self._codec:
            return self._codec[channel_id]
        ch = self.channels.get(channel_id)
        if ch is None or ch.topic != CYCLE_TOPIC:
            return None
        if ch.message_encoding == "json":
            c = "json"
        elif ch.message_encoding == "cdr":
            schema = self.schemas.get(ch.schema_id)
            if schema is None or schema.encoding != "ros2msg":
                raise ValueError(f"{self.path}: cycle channel in cdr without its ros2msg schema")
            from .cdr import CycleEncoding
            try:
                c = CycleEncoding(text=schema.data.decode())
            except (UnicodeDecodeError, ValueError) as exc:
                raise ValueError(f"{self.path}: cycle schema {schema.name!r}: {exc}") from None
        else:
            raise ValueError(f"{self.path}: cycle messages in encoding {ch.message_encoding!r} "
                             f"(not an epneu-rt log?)")
        self._codec[channel_id] = c
        return c

    def names(self) -> tuple | None:
        """Field names from the cycle schema, when it is known already (binary logs)."""
        for cid, ch in self.channels.items():
            if ch.topic == CYCLE_TOPIC:
                c = self.codec(cid)
                if c != "json":
                    return c.names
        return None

    # -- data ----------------------------------------------------------------------------
    def rows(self, names: tuple, columns: Sequence[str]) -> Iterator:
        stash, self._stash = self._stash, []
        pending: list = []          # (channel id, payload) of loose messages (unchunked files)
        for rec in _chain(stash, self._it):
            if self._note(rec):
                continue
            if isinstance(rec, Chunk):
                if pending:
                    yield from self._messages(pending, names, columns)
                    pending = []
                arr = self._chunk(rec, names, columns)
                if arr is not None and len(arr):
                    self.cycles += len(arr)
                    yield arr
            elif isinstance(rec, Message):
                pending.append((rec.channel_id, rec.data, rec.log_time))
                if len(pending) >= 4096:
                    yield from self._messages(pending, names, columns)
                    pending = []
        if pending:
            yield from self._messages(pending, names, columns)

    def _chunk(self, chunk: Chunk, names, columns):
        import numpy as np
        try:
            data = _decompress(chunk)
        except Exception as exc:
            raise self._corrupt(f"chunk at {chunk.message_start_time} ns: {type(exc).__name__}: {exc}") from exc
        if chunk.uncompressed_crc != 0:
            crc = zlib.crc32(data)
            if crc != chunk.uncompressed_crc:
                raise self._corrupt(f"chunk CRC {crc:#010x}, stored {chunk.uncompressed_crc:#010x}")
        # fast path: a chunk of nothing but fixed-size binary cycle messages of one channel
        if len(data) >= 31 and data[0] == Opcode.MESSAGE:
            cid = _MSG_HDR.unpack_from(data, 9)[0]
            c = self.codec(cid)
            if c is not None and c != "json":
                from .mcapfile import MESSAGE_HEADER
                rdt = np.dtype(MESSAGE_HEADER + [("data", c.dtype)])
                if len(data) % rdt.itemsize == 0:
                    recs = np.frombuffer(data, dtype=rdt)
                    if (np.all(recs["opcode"] == Opcode.MESSAGE) and np.all(recs["length"] == rdt.itemsize - 9)
                            and np.all(recs["channel_id"] == cid)):
                        return c.decode(recs["data"], columns, recs["log_time"])
        # anything else: record by record
        got = list(self._messages(list(self._walk(data)), names, columns))
        if not got:
            return None
        return got[0] if len(got) == 1 else np.concatenate(got)

    def _walk(self, data: bytes):
        """(channel id, payload, log time) of the messages of a chunk; schemas and channels noted."""
        pos, end = 0, len(data)
        while pos < end:
            if end - pos < 9:
                raise self._corrupt("partial record inside a chunk")
            op, length = _REC_HDR.unpack_from(data, pos)
            body = pos + 9
            if body + length > end:
                raise self._corrupt("record overruns its chunk")
            if op == Opcode.MESSAGE:
                if length < 22:
                    raise self._corrupt("short message record")
                cid, _seq, log_time, _pub = _MSG_HDR.unpack_from(data, body)
                yield cid, data[body + 22:body + length], log_time
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                stream = ReadDataStream(io.BytesIO(data[body:body + length]))
                self._note(Schema.read(stream) if op == Opcode.SCHEMA else Channel.read(stream))
            pos = body + length

    def _messages(self, msgs, names, columns):
        """Rows of loose (channel id, payload, log time) messages, in order; faults collected."""
        run_codec, run, times = None, [], []
        out = []

        def flush():
            if run:
                out.append(self._decode(run_codec, run, names, columns, times))

        for cid, payload, log_time in msgs:
            c = self.codec(cid)
            if c is None:
                ch = self.channels.get(cid)
                if ch is not None and ch.topic == FAULT_TOPIC:
                    try:
                        self.faults.append(json.loads(payload))
                    except ValueError:
                        pass
                continue
            if c is not run_codec:
                flush()
                run_codec, run, times = c, [], []
            run.append(payload)
            times.append(log_time)
        flush()
        for arr in out:
            if len(arr):
                yield arr

    def _decode(self, codec, payloads, names, columns, log_times):
        import numpy as np
        if codec == "json":
            decoded = json.loads(b"[" + b",".join(payloads) + b"]")
            get = itemgetter(*columns) if len(columns) > 1 else (lambda d, k=columns[0]: (d[k],))
            rows = []
            for j, d in enumerate(decoded):
                if not isinstance(d, dict):
                    raise ValueError(f"{self.path}: cycle message {self.cycles + j} is a JSON "
                                     f"{type(d).__name__}, not an object")
                try:
                    rows.append(get(d))
                except KeyError:
                    rows.append(tuple(d.get(n) for n in columns))
            return np.array(rows, dtype=float).reshape(len(rows), len(columns))
        size = codec.size
        bad = next((len(p) for p in payloads if len(p) != size), None)
        if bad is not None:
            raise ValueError(f"{self.path}: cycle message of {bad} bytes, the schema's are {size}")
        return codec.decode(codec.from_bytes(b"".join(payloads)), columns, np.array(log_times, dtype=np.uint64))


def _chain(first, rest):
    yield from first
    yield from rest


class CycleStream:
    """One pass over a cycle log in bounded memory.

    ``names``, ``metadata`` (the first file's records before its data; more, e.g. ``clock``,
    as they come) and ``files`` are known on opening; :meth:`batches` hands out float arrays
    ``(k, len(columns))``; ``faults``, ``truncated``, ``files`` (those used) and ``cycles``
    are complete once it is exhausted."""

    def __init__(self, path: "str | os.PathLike | Iterable[str]"):
        if isinstance(path, (str, os.PathLike)):
            first = os.fspath(path)
            if not os.path.exists(first):
                raise FileNotFoundError(first)
            self.candidates = _rotated_set(first)
            self.explicit = False
        else:
            self.candidates = [os.fspath(p) for p in path]
            if not self.candidates:
                raise ValueError("read_cycles: empty list of files")
            self.explicit = True
        self.metadata: dict = {}
        self.faults: list = []
        self.truncated = False
        self.files: list[str] = []
        self.cycles = 0
        self._first = _File(self.candidates[0], self.metadata)
        try:
            self._first.head()
            if "recording" not in self.metadata:
                raise ValueError(f"{self.candidates[0]}: not an epneu-rt log (no 'recording' metadata; "
                                 f"written by another tool?)")
            names = self._first.names()
        except BaseException:
            self._first.close()
            raise
        self.names = tuple(names or self.metadata.get("recording", {}).get("fields") or FIELD_NAMES)
        self.run_id = self.metadata["recording"].get("run_id")
        self._used = False

    def batches(self, columns: Sequence[str] | None = None, rows: int = BATCH_ROWS) -> Iterator:
        """Float arrays ``(k, len(columns))`` (all fields by default), oldest first, each at least
        ``rows`` rows (but the last); one pass only."""
        import numpy as np
        if self._used:
            raise RuntimeError("a CycleStream is read once")
        self._used = True
        columns = tuple(self.names if columns is None else columns)
        missing = [c for c in columns if c not in self.names]
        if missing:
            raise KeyError(f"no field {missing[0]!r} in this log (fields: {', '.join(self.names)})")
        buf, nbuf = [], 0
        for i, path in enumerate(self.candidates):
            f = self._first if i == 0 else _File(path, {})
            try:
                if i > 0:
                    f.head()
                    rid = f.own_meta.get("recording", {}).get("run_id")
                    if not self.explicit and rid != self.run_id:
                        break          # a stale sibling of an earlier run
                    for k, v in f.own_meta.items():
                        self.metadata.setdefault(k, v)
                    f.metadata = self.metadata
                for arr in f.rows(self.names, columns):
                    buf.append(arr)
                    nbuf += len(arr)
                    if nbuf >= rows:
                        yield buf[0] if len(buf) == 1 else np.concatenate(buf)
                        self.cycles += nbuf
                        buf, nbuf = [], 0
            finally:
                f.close()
            self.files.append(path)
            self.faults.extend(f.faults)
            self.truncated = self.truncated or f.truncated
        if buf:
            self.cycles += nbuf
            yield buf[0] if len(buf) == 1 else np.concatenate(buf)
        for fault in self.faults:
            if isinstance(fault, dict) and fault.get("t") is None:
                fault["t"] = float("nan")

    def close(self) -> None:
        self._first.close()


def open_cycles(path: "str | os.PathLike | Iterable[str]") -> CycleStream:
    """Open a cycle log for one streaming pass (see :class:`CycleStream`). Raises
    ``FileNotFoundError`` for a missing file, ``ValueError`` for one that is not an epneu-rt
    MCAP log (another tool's, malformed, corrupt: the message says which)."""
    return CycleStream(path)


def read_cycles(path: "str | os.PathLike | Iterable[str]", columns: Sequence[str] | None = None) -> CycleLog:
    """Read a cycle log: one file, the first file of a rotated set, or a list of files; all
    rows in memory (``columns``: only those fields). For logs of any length, stream with
    :func:`open_cycles`.

    Tolerant: a file cut short (killed writer) yields the messages of its complete chunks and
    ``truncated=True``. Raises ``FileNotFoundError`` for a missing file and ``ValueError``
    for a file that is not an epneu-rt MCAP log or is damaged."""
    import numpy as np  # here, not at the top: the writer process imports this package too
    s = CycleStream(path)
    names = tuple(s.names if columns is None else columns)
    parts = list(s.batches(names))
    data = np.concatenate(parts) if parts else np.empty((0, len(names)))
    return CycleLog(names=names, data=data, metadata=s.metadata, faults=s.faults,
                    truncated=s.truncated, files=s.files)

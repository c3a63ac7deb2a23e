"""A chunked, indexed MCAP writer for batches of fixed-size messages, built with numpy.

Why not ``mcap.writer.Writer`` for the cycles: it costs ~9 us per message here (a ``Message``
object, six ``struct.pack`` calls and a ``BytesIO`` write per message, then a Python loop per
message-index entry at each chunk end): ~110 k messages/s on an idle core, short of the
>= 120 k rows/s of a fast run. Here a batch of messages is one numpy structured array (the
31-byte MCAP message record header + the payload), its chunk bytes one ``tobytes()``, its
message index one array of ``(log_time, offset)`` pairs.

Everything else is the ``mcap`` package's own record classes (``Header``, ``Schema``,
``Channel``, ``Metadata``, ``Chunk``, ``ChunkIndex``, ``MetadataIndex``, ``Statistics``,
``SummaryOffset``, ``DataEnd``, ``Footer``) serialised by their own ``write``; the file
layout is the one ``Writer`` produces, with two differences: schemas and channels are
written in the data section at registration, outside chunks (valid MCAP; a file killed
before its first chunk still declares its channels), and the data section CRC in
``DataEnd`` is computed (``Writer`` leaves it 0). Chunks carry the CRC of their
uncompressed records; the summary (schemas, channels, statistics, chunk and metadata
indexes, summary offsets) and its CRC in the footer are as ``Writer`` writes them.
Checked by ``mcap``'s own readers (``make_reader`` with its summary, ``StreamReader`` with
``validate_crcs=True``) and ROS 2 decoding in ``tests/test_recording.py``.
"""
from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)

try:
    import zstandard
except ImportError:  # pragma: no cover - a dependency of mcap
    zstandard = None

__all__ = ["McapFile", "MAGIC", "MESSAGE_HEADER", "FAST_ZSTD_LEVEL", "REALTIME_ZSTD_LEVEL"]

MAGIC = b"\x89MCAP0\r\n"
#: an MCAP message record before its data: opcode, record length, channel, sequence, times
MESSAGE_HEADER = [("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                  ("log_time", "<u8"), ("publish_time", "<u8")]
_MSG_HDR_SIZE = 31
_MESSAGE_INDEX_HDR = struct.Struct("<BQHI")
#: zstd level of the chunks: FAST_ZSTD_LEVEL where the writer must keep up with a fast run
#: (~0.5 us a message); REALTIME_ZSTD_LEVEL where rows come at the loop's rate (a 1 kHz writer
#: idles): 3.4 % smaller logs for ~11 us a message, ~1 % of a core (docs/benchmarks.md)
FAST_ZSTD_LEVEL = 3
REALTIME_ZSTD_LEVEL = 15


def _record(rec) -> bytes:
    b = RecordBuilder()
    rec.write(b)
    return b.end()


class McapFile:
    """Writes one MCAP file to ``fh`` (which it does not close).

    ``add_batch`` and ``add_message`` append to the chunk in progress; a chunk ends when its
    records exceed ``chunk_size`` bytes (``record.chunk_size``, which the writer passes; as
    ``Writer`` does), at :meth:`flush` and at :meth:`finish`. ``chunks_ended`` counts them (a caller sees a chunk end as a change)."""

    def __init__(self, fh: IO[bytes], *, chunk_size: int, compression: str = "zstd",
                 library: str = "epneu-rt", profile: str = "", level: int = FAST_ZSTD_LEVEL):
        if compression == "zstd" and zstandard is None:  # pragma: no cover
            compression = ""
        if compression not in ("zstd", ""):
            raise ValueError(f"compression {compression!r}: zstd or '' (none)")
        self.fh = fh
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self._zstd = zstandard.ZstdCompressor(level=int(level)) if compression == "zstd" else None
        self.pos = 0
        self.crc = 0
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.stats = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                                metadata_count=0, chunk_count=0, message_start_time=0, message_end_time=0,
                                channel_message_counts=defaultdict(int))
        self.chunks_ended = 0
        self._dtypes: dict[int, np.dtype] = {}
        self._reset_chunk()
        self.finished = False
        self._write(MAGIC)
        self._write(_record(Header(profile=profile, library=library)))

    # -- plumbing -------------------------------------------------------------------------
    def _write(self, data) -> None:
        self.fh.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)

    def _reset_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._len = 0
        self._index: dict[int, list[np.ndarray]] = defaultdict(list)
        self._n = 0
        self._t_min = None
        self._t_max = None

    def _times(self, t_min: int, t_max: int, n: int, channel_id: int) -> None:
        self._t_min = t_min if self._t_min is None else min(self._t_min, t_min)
        self._t_max = t_max if self._t_max is None else max(self._t_max, t_max)
        st = self.stats
        st.message_start_time = t_min if st.message_count == 0 else min(st.message_start_time, t_min)
        st.message_end_time = max(st.message_end_time, t_max)
        st.message_count += n
        st.channel_message_counts[channel_id] += n
        self._n += n

    def record_dtype(self, size: int) -> np.dtype:
        """dtype of a whole message record with ``size`` bytes of data."""
        dt = self._dtypes.get(size)
        if dt is None:
            dt = self._dtypes[size] = np.dtype(MESSAGE_HEADER + [("data", f"V{size}")])
        return dt

    # -- the file's records ---------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self.schemas) + 1
        s = self.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=bytes(data))
        self.stats.schema_count += 1
        self._write(_record(s))
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict | None = None) -> int:
        cid = len(self.channels) + 1
        c = self.channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                         schema_id=schema_id, metadata=dict(metadata or {}))
        self.stats.channel_count += 1
        self._write(_record(c))
        return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = _record(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=self.pos, length=len(rec), name=name))
        self.stats.metadata_count += 1
        self._write(rec)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """One message of any size (faults)."""
        rec = _record(Message(channel_id=channel_id, log_time=log_time, data=data,
                              publish_time=publish_time, sequence=sequence))
        self._index[channel_id].append(np.array([[log_time, self._len]], dtype="<u8"))
        self._parts.append(rec)
        self._len += len(rec)
        self._times(log_time, log_time, 1, channel_id)
        if self._len > self.chunk_size:
            self._end_chunk()

    def add_batch(self, channel_id: int, log_times: np.ndarray, messages: np.ndarray,
                  sequences: np.ndarray, publish_times: np.ndarray | None = None) -> None:
        """Messages of one size: ``messages`` a structured (or void) array ``(n,)``, its
        itemsize the message size; ``log_times``/``publish_times`` ns, ``sequences`` u32."""
        n = len(messages)
        if n == 0:
            return
        size = messages.dtype.itemsize
        rec = np.empty(n, self.record_dtype(size))
        rec["opcode"] = Opcode.MESSAGE
        rec["length"] = _MSG_HDR_SIZE - 9 + size
        rec["channel_id"] = channel_id
        rec["sequence"] = sequences
        rec["log_time"] = log_times
        rec["publish_time"] = log_times if publish_times is None else publish_times
        rec["data"] = messages.view(f"V{size}")
        rs = rec.dtype.itemsize
        i = 0
        while i < n:
            # as Writer: records are added until the chunk exceeds chunk_size, then it ends
            fit = max(0, self.chunk_size - self._len) // rs + 1
            j = min(n, i + fit)
            part = rec[i:j]
            lt = part["log_time"]
            idx = np.empty((j - i, 2), dtype="<u8")
            idx[:, 0] = lt
            idx[:, 1] = self._len + np.arange(j - i, dtype=np.uint64) * rs
            self._index[channel_id].append(idx)
            self._parts.append(part.tobytes())
            self._len += (j - i) * rs
            self._times(int(lt.min()), int(lt.max()), j - i, channel_id)
            if self._len > self.chunk_size:
                self._end_chunk()
            i = j

    def _end_chunk(self) -> None:
        if self._n == 0:
            return
        data = b"".join(self._parts)
        comp = self._zstd.compress(data) if self._zstd is not None else data
        chunk = Chunk(compression=self.compression, data=comp, message_start_time=self._t_min,
                      message_end_time=self._t_max, uncompressed_crc=zlib.crc32(data),
                      uncompressed_size=len(data))
        start = self.pos
        self._write(_record(chunk))
        length = self.pos - start
        mi_start = self.pos
        offsets = {}
        for cid, parts in self._index.items():
            entries = np.concatenate(parts) if len(parts) > 1 else parts[0]
            body = entries.tobytes()
            offsets[cid] = self.pos
            self._write(_MESSAGE_INDEX_HDR.pack(Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body)) + body)
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=self._t_min, message_end_time=self._t_max, chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets, message_index_length=self.pos - mi_start,
            compression=self.compression, compressed_size=len(comp), uncompressed_size=len(data)))
        self.stats.chunk_count += 1
        self.chunks_ended += 1
        self._reset_chunk()

    def flush(self) -> None:
        """End the chunk in progress (if any) and flush ``fh`` to the kernel (no fsync)."""
        self._end_chunk()
        self.fh.flush()

    def room(self, size: int) -> int:
        """Messages of ``size`` data bytes that :meth:`add_batch` takes before the chunk in
        progress ends (the last of them ends it): a caller that adds at most this many never
        leaves part of its batch in the next chunk."""
        return max(0, self.chunk_size - self._len) // (_MSG_HDR_SIZE + size) + 1

    @property
    def pending_bytes(self) -> int:
        """Uncompressed bytes of the chunk in progress."""
        return self._len

    def finish(self) -> None:
        """Last chunk, data end (with the data section's CRC), summary, footer, magic."""
        if self.finished:
            return
        self._end_chunk()
        self._write(_record(DataEnd(data_section_crc=self.crc)))
        summary_start = self.pos
        b = RecordBuilder()
        offsets = []

        def group(opcode, records):
            start = b.count
            for r in records:
                r.write(b)
            if b.count > start:
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                             group_length=b.count - start))

        group(Opcode.SCHEMA, self.schemas.values())
        group(Opcode.CHANNEL, self.channels.values())
        group(Opcode.STATISTICS, [self.stats])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self.fh.write(summary)
        self.pos += len(summary)
        self.fh.write(_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                     summary_crc=crc)))
        self.fh.write(MAGIC)
        self.fh.flush()
        self.finished = True

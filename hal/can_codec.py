"""CAN frame layouts compiled once from the DBC file, for the 1 kHz hot path.

The DBC file (``configs/epneu.dbc`` by default, ``can.dbc`` in the
configuration) is the single source of truth: :func:`load` reads it with
cantools and turns each message into a :class:`FrameCodec` whose ``encode``
and ``decode`` are small Python functions generated for that message, with
its bit positions, masks, scales and offsets written in as constants. They
compute exactly what cantools computes (same ``round``, same
``raw * scale + offset``), in a fraction of the time
(``scripts/bench-codec`` prints both; ``tests/test_can_codec.py`` checks that
they agree on every frame). Differences from ``cantools`` by design:

* ``encode`` takes the signal values positionally, in the DBC's signal order,
  and never raises for a finite value: a value outside the signal's
  ``[minimum, maximum]`` (or outside what its bits can hold) is clamped to the
  nearest end, where cantools (``strict=True``) raises. A NaN raises
  :class:`ValueError` and an infinity :class:`OverflowError` (from ``round``).
* ``decode`` returns a tuple in signal order, does not map value tables
  (``VAL_``) to names, and does not check the length: callers check
  ``len(data) == codec.length`` first (a short frame is a fault to count, not
  an exception to raise in the hot path).

Only Intel (little-endian) integer signals are compiled; a DBC with other
signals raises :class:`CodecError` at load time, before any frame is sent.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import cantools


class CodecError(ValueError):
    """The DBC cannot be compiled (unknown message, unsupported signal...)."""


@dataclass(frozen=True)
class SignalLayout:
    name: str
    start: int
    length: int
    signed: bool
    scale: float | int
    offset: float | int
    #: raw integer limits used for clamping on encode
    raw_min: int
    raw_max: int
    #: "identity" (raw returned as int), "integer" (int scale/offset), "linear" (float)
    kind: str
    unit: str = ""


@dataclass
class FrameCodec:
    """One message: its layout and its compiled encode/decode functions."""

    name: str
    frame_id: int
    length: int
    signals: tuple[SignalLayout, ...]
    encode: Callable[..., bytes] = field(repr=False)
    decode: Callable[[bytes], tuple] = field(repr=False)
    source: str = field(repr=False, default="")

    @property
    def signal_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.signals)

    def index(self, signal: str) -> int:
        """Position of ``signal`` in encode's arguments and decode's tuple."""
        try:
            return self.signal_names.index(signal)
        except ValueError:
            raise CodecError(f"message {self.name} has no signal {signal!r} "
                             f"(has: {', '.join(self.signal_names)})") from None

    # Convenience (not for the hot path): dict in, dict out, like cantools.
    def encode_dict(self, values: dict[str, Any]) -> bytes:
        return self.encode(*(values[n] for n in self.signal_names))

    def decode_dict(self, data: bytes) -> dict[str, Any]:
        return dict(zip(self.signal_names, self.decode(data)))


def _signal_layout(msg, sig) -> SignalLayout:
    if sig.byte_order != "little_endian":
        raise CodecError(f"{msg.name}.{sig.name}: only little-endian (Intel, @1) signals are supported")
    if sig.is_float:
        raise CodecError(f"{msg.name}.{sig.name}: IEEE float signals are not supported")
    if sig.is_multiplexer or sig.multiplexer_ids:
        raise CodecError(f"{msg.name}.{sig.name}: multiplexed signals are not supported")
    conv = sig.conversion
    cname = type(conv).__name__
    if cname == "NamedSignalConversion":  # value table on top of a numeric conversion
        conv = conv._conversion  # noqa: SLF001 - cantools keeps the numeric part here
        cname = type(conv).__name__
    if cname == "IdentityConversion":
        kind, scale, offset = "identity", 1, 0
    elif cname == "LinearIntegerConversion":
        kind, scale, offset = "integer", conv.scale, conv.offset
    elif cname == "LinearConversion":
        kind, scale, offset = "linear", float(conv.scale), float(conv.offset)
    else:
        raise CodecError(f"{msg.name}.{sig.name}: unsupported conversion {cname}")
    if sig.is_signed:
        lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo, hi = 0, (1 << sig.length) - 1
    # Narrow to the DBC's physical range when one is given (min == max == 0 means none).
    if sig.minimum is not None and sig.maximum is not None and (sig.minimum, sig.maximum) != (0, 0):
        a = (sig.minimum - offset) / scale
        b = (sig.maximum - offset) / scale
        a, b = min(a, b), max(a, b)
        lo = max(lo, math.ceil(round(a, 6)))
        hi = min(hi, math.floor(round(b, 6)))
    if lo > hi:
        raise CodecError(f"{msg.name}.{sig.name}: empty range")
    return SignalLayout(sig.name, sig.start, sig.length, sig.is_signed, scale, offset, lo, hi, kind,
                        sig.unit or "")


def _compile(name: str, length: int, signals: tuple[SignalLayout, ...]) -> tuple[Callable, Callable, str]:
    args = [f"v{i}" for i in range(len(signals))]
    enc = [f"def encode({', '.join(args)}):"]
    parts = []
    for i, s in enumerate(signals):
        v = f"v{i}"
        if s.kind == "identity":
            expr = f"round({v})"
        elif s.offset == 0:  # x - 0 == x exactly, so cantools' result is unchanged
            expr = f"round({v} / {s.scale!r})"
        else:
            expr = f"round(({v} - {s.offset!r}) / {s.scale!r})"
        enc.append(f"    r{i} = {expr}")
        enc.append(f"    if r{i} < {s.raw_min}: r{i} = {s.raw_min}")
        enc.append(f"    elif r{i} > {s.raw_max}: r{i} = {s.raw_max}")
        mask = (1 << s.length) - 1
        term = f"(r{i} & {mask:#x})" if s.signed else f"r{i}"
        parts.append(f"({term} << {s.start})" if s.start else term)
    enc.append(f"    return ({' | '.join(parts) or '0'}).to_bytes({length}, 'little')")

    dec = ["def decode(data):", "    raw = _from_bytes(data, 'little')"]
    outs = []
    for i, s in enumerate(signals):
        mask = (1 << s.length) - 1
        shifted = f"(raw >> {s.start})" if s.start else "raw"
        dec.append(f"    r{i} = {shifted} & {mask:#x}")
        if s.signed:
            dec.append(f"    if r{i} & {1 << (s.length - 1):#x}: r{i} -= {1 << s.length:#x}")
        if s.kind == "identity":
            outs.append(f"r{i}")
        elif s.offset == 0 and s.scale > 0:  # adding 0 changes nothing (no -0.0 can arise)
            outs.append(f"r{i} * {s.scale!r}")
        else:
            outs.append(f"r{i} * {s.scale!r} + {s.offset!r}")
    dec.append(f"    return ({', '.join(outs)}{',' if len(outs) == 1 else ''})")
    source = "\n".join(enc) + "\n\n" + "\n".join(dec) + "\n"
    namespace: dict[str, Any] = {"_from_bytes": int.from_bytes}
    exec(compile(source, f"<can_codec {name}>", "exec"), namespace)  # noqa: S102 - our own generated code
    return namespace["encode"], namespace["decode"], source


def compile_message(msg) -> FrameCodec:
    """Compile one ``cantools.database.can.Message``."""
    if msg.is_container or msg.is_fd and msg.length > 8:
        raise CodecError(f"{msg.name}: only classic CAN frames are supported")
    signals = tuple(_signal_layout(msg, s) for s in msg.signals)
    encode, decode, source = _compile(msg.name, msg.length, signals)
    return FrameCodec(msg.name, msg.frame_id, msg.length, signals, encode, decode, source)


@dataclass
class Layout:
    """Every message of a DBC, compiled; ``db`` is the cantools database it came from."""

    path: str
    db: Any
    messages: dict[str, FrameCodec]

    def __getitem__(self, name: str) -> FrameCodec:
        try:
            return self.messages[name]
        except KeyError:
            raise CodecError(f"{self.path}: no message {name!r} (has: {', '.join(self.messages)})") from None


def load(path: str) -> Layout:
    """Read the DBC at ``path`` with cantools and compile every message."""
    try:
        db = cantools.database.load_file(path, database_format="dbc", strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
        raise CodecError(f"cannot load DBC {path}: {exc}") from None
    return Layout(path, db, {m.name: compile_message(m) for m in db.messages})


# Message names the daemon uses (the DBC may hold more).
CMD_P = "EPNEU_CMD_P"
CMD_N = "EPNEU_CMD_N"
SENSORS = "EPNEU_SENSORS"
STATUS = "EPNEU_STATUS"
#: the perturbation actuator's frames (used when load.enabled)
LOAD_CMD = "EPNEU_LOAD_CMD"
LOAD_SENSOR = "EPNEU_LOAD_SENSOR"

#: status.state values (VAL_ 769 state in the DBC)
STATE_INIT, STATE_RUNNING, STATE_SAFE, STATE_FAULTED = 0, 1, 2, 3
#: status.fault codes by fault kind (VAL_ 769 fault in the DBC)
FAULT_CODES = {"none": 0, "bus_off": 1, "can_error": 2, "tx_queue_full": 3, "tx_error": 4,
               "bad_frames": 5, "stale": 6, "no_sensor": 7, "rx_error": 8, "bad_command": 9}
FAULT_OTHER = 255

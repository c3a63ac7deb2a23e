"""The bench over CAN, on python-can: backend ``socketcan``.

Any python-can interface named by ``can.interface`` works (``socketcan`` on
the bench, ``virtual`` or ``udp_multicast`` in tests); the frame layout comes
from the DBC file ``can.dbc`` (compiled once, see :mod:`hal.can_codec`), the
wire IDs from ``can.ids``.

Everything happens in the caller's thread: :meth:`read` drains the receive
queue without blocking, :meth:`wait_for_sample` blocks in ``bus.recv`` until a
new sensor frame (``loop.trigger: sensor_frame``). There is no listener thread
(python-can's Notifier thread dies silently on an exception in a listener).

The backend fills in :class:`~hal.base.BenchBackend`'s hooks (``_open``, ``_read``,
``_write``, ...); the public template methods there check the order of calls, keep
non-finite commands off the bus and translate any other exception. The sensor stream's
bookkeeping (counter unwrapping, retransmissions, gaps, age) is
:class:`~hal.samples.SampleTracker`'s.

Defined behaviour, each counted in :meth:`stats`; a fault is a
:class:`~hal.base.HalOperationError` whose ``kind`` names it (and whose ``errno``
is the OS error number where one caused it), raised from the next
``read``/``write``/``wait_for_sample`` caller (the loop then calls
:meth:`safe_state`):

=======================  ==========================================  ====================
condition                reaction                                    fault ``kind``
=======================  ==========================================  ====================
transmit queue full      frame dropped, counted; fault when           ``tx_queue_full``
(ENOBUFS)                ``can.max_tx_failures`` writes in a row
                         lost a frame
other transmit error     counted, fault at once                       ``tx_error``
bus-off error frame      counted, fault at once                       ``bus_off``
other error frame        counted, fault at once                       ``can_error``
foreign frame (other ID, ignored, counted (``foreign_ids``; own      none
  extended or remote)    frames looped back: ``own_frames``)
wrong length (sensors)   dropped, counted (``bad_length``)            ``bad_frames`` above
counter jump / changed   sample used, counted (``counter_jumps``)     ``can.max_bad_frames_per_s``
  repeat                                                              over ``bad_frames_window_s``
exact repeat             ignored (a retransmission), counted          none
                         (``duplicate_samples``); refreshes the age
newest sample too old    counted (``stale_reads``)                    ``stale``
  (> ``stale_after_s``)
no sensor frame within   ``open()`` fails                             ``no_sensor``
  ``open_timeout_s``
receive error            counted                                      ``rx_error``
non-finite command       safe state (never sent), fault               ``bad_command``
=======================  ==========================================  ====================

The age of a sample is the wall clock now minus the frame's receive
timestamp (kernel timestamp on SocketCAN); staleness is judged on it.
``Measurement.seq`` is the sensor frame's 8-bit rolling counter unwrapped (it
advances by the counter difference, so lost samples show as a jump in
``seq``). ``Measurement.t`` is the sample's time on the sensor node's clock,
mapped onto the loop's: ``now - age`` at the first read, then one period
(``1 / loop.rate_hz``) per ``seq`` -- exact sample spacing, so that rates
computed from it do not pick up the host's scheduling jitter, in wall-clock
and in lockstep runs alike.

With ``interface: socketcan`` and ``kernel_filters`` (default), the kernel
passes only the sensor ID and the two command IDs (a second node commanding
our servo-distributors is counted as ``command_conflicts``) plus error
frames, so ``foreign_ids`` then counts only what gets through the filter. On
other interfaces the backend filters itself and counts every foreign frame.

The constructor takes plain, required keyword arguments, one per ``can.*`` key of the same
name (plus ``safe_voltage``, ``load_enabled`` and the loop's ``sample_period_s``): this package
imports nothing from ``epneu_rt``, so the defaults live once, in the configuration's schema, and
the caller (:func:`epneu_rt.assemble.socketcan_backend`) passes the validated values.

Why one module of ~600 lines: the backend is one object over one bus (open, drain, decode,
send, the fault table above); its hooks share the counters and the fault precedence, and its
pure helpers are the few functions at the top. The frame layout is :mod:`hal.can_codec`'s, the
sample bookkeeping :mod:`hal.samples`'.
"""
from __future__ import annotations

import collections
import errno
import logging
import math
import os
import time

import can

from . import can_codec
from .base import BenchBackend, HalConfigError, HalError, HalOperationError, HalTimeoutError, Measurement
from .samples import SampleTracker

log = logging.getLogger("epneu.hal.socketcan")

# linux/can/error.h: error class bits (in the error frame's ID)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
ERROR_CLASS_NAMES = {CAN_ERR_TX_TIMEOUT: "tx_timeout", CAN_ERR_LOSTARB: "lost_arbitration",
                     CAN_ERR_CRTL: "controller", CAN_ERR_PROT: "protocol", CAN_ERR_TRX: "transceiver",
                     CAN_ERR_ACK: "no_ack", CAN_ERR_BUSOFF: "bus_off", CAN_ERR_BUSERROR: "bus_error",
                     CAN_ERR_RESTARTED: "restarted"}

#: fault kinds in order of precedence when several happen in one drain
_PRECEDENCE = ("bus_off", "can_error", "rx_error", "tx_error", "tx_queue_full", "bad_frames", "stale")

#: frames drained per read() at most: bounds one read under a flood (a 1 Mbit/s bus carries
#: < 9000 frames/s), yet clears the backlog left by a slow start in one go
MAX_DRAIN = 4096



def error_classes(error_id: int) -> list[str]:
    """Names of the error classes set in an error frame's ID."""
    return [n for bit, n in ERROR_CLASS_NAMES.items() if error_id & bit] or [f"{error_id:#x}"]


def _errno(exc: Exception) -> int | None:
    """The OS error number behind a python-can or OS error (python-can's ``error_code``), if any."""
    return exc.errno if isinstance(exc, OSError) else getattr(exc, "error_code", None)


def _is_queue_full(exc: can.CanError) -> bool:
    code = getattr(exc, "error_code", None)
    if code in (errno.ENOBUFS, errno.EAGAIN):
        return True
    # python-can's socketcan select() timeout and the virtual bus's full receiver queue
    text = str(exc).lower()
    return code is None and ("buffer full" in text or "one or more recipients" in text)


class SocketCanBackend(BenchBackend):
    """The bench over CAN. Every argument is required and named as its ``can.*`` key (the
    schema's defaults: epneu_rt/config/schema.py, ``CanSection``); ``ids``: ``can.ids`` (a mapping with
    ``command_p``, ``command_n``, ``sensors``, ``status``, ``load_command``, ``load_sensor``);
    ``dbc_path``: the frame layout, resolved by the caller; ``safe_voltage``:
    ``safety.safe_voltage`` (V); ``load_enabled``: ``load.enabled``; ``sample_period_s``: the
    sensor node's period, 1 / ``loop.rate_hz``."""

    name = "socketcan"
    supports_fast = False
    non_finite_kind = "bad_command"     # the fault code the status frame and the emulator know

    def __init__(self, *, interface: str, channel: str, dbc_path: str, bitrate: int, ids,
                 stale_after_s: float, max_tx_failures: int, max_bad_frames_per_s: float,
                 bad_frames_window_s: float, receive_own_messages: bool, open_timeout_s: float,
                 status_period_s: float, kernel_filters: bool, tx_timeout_s: float, bus_options,
                 safe_voltage: float, load_enabled: bool, sample_period_s: float):
        try:
            self.interface = str(interface)
            self.channel = str(channel)
            self.dbc_path = str(dbc_path)
            self.bitrate = int(bitrate)
            self.id_cmd_p, self.id_cmd_n = int(ids["command_p"]), int(ids["command_n"])
            self.id_sensors, self.id_status = int(ids["sensors"]), int(ids["status"])
            self.id_load_cmd, self.id_load_sensor = int(ids["load_command"]), int(ids["load_sensor"])
            self.stale_after_s = float(stale_after_s)
            self.max_tx_failures = int(max_tx_failures)
            self.max_bad_frames_per_s = float(max_bad_frames_per_s)
            self.receive_own_messages = bool(receive_own_messages)
            self.open_timeout_s = float(open_timeout_s)
            self.status_period_s = float(status_period_s)
            self.kernel_filters = bool(kernel_filters)
            self.bad_frames_window_s = float(bad_frames_window_s)
            self.tx_timeout_s = float(tx_timeout_s)
            self.bus_options = dict(bus_options)
            self.safe_voltage = float(safe_voltage)
            # the perturbation actuator's node (load.enabled): its force reference goes out with
            # the valves' commands (load first), its measured force comes back in
            # Measurement.load_force
            self.load_enabled = bool(load_enabled)
            # the sensor node samples at the loop's rate (one frame per period)
            self._sample_period = float(sample_period_s)
        except (KeyError, TypeError, ValueError) as exc:
            raise HalConfigError(f"can: incomplete configuration ({exc!r})") from None
        used = [self.id_cmd_p, self.id_cmd_n, self.id_sensors, self.id_status]
        if self.load_enabled:
            used += [self.id_load_cmd, self.id_load_sensor]
        if len(set(used)) != len(used):
            raise HalConfigError(f"can.ids: the {len(used)} IDs in use must differ, got {[hex(i) for i in used]}")
        if self.bad_frames_window_s <= 0 or self.open_timeout_s < 0:
            raise HalConfigError("can.bad_frames_window_s must be > 0 and can.open_timeout_s >= 0")
        self._bad_limit = self.max_bad_frames_per_s * self.bad_frames_window_s

        self.layout = can_codec.load(self.dbc_path)  # CodecError (a ValueError) names the problem
        try:
            self._c_cmd_p = self.layout[can_codec.CMD_P]
            self._c_cmd_n = self.layout[can_codec.CMD_N]
            self._c_sensors = self.layout[can_codec.SENSORS]
            self._c_status = self.layout[can_codec.STATUS]
            if self.load_enabled:
                self._c_load_cmd = self.layout[can_codec.LOAD_CMD]
                self._c_load_sensor = self.layout[can_codec.LOAD_SENSOR]
        except can_codec.CodecError as exc:
            raise HalConfigError(str(exc)) from None
        if self.load_enabled:
            if self._c_load_cmd.signal_names != ("force", "counter", "sample_counter", "safe"):
                raise HalConfigError(f"{self.dbc_path}: {can_codec.LOAD_CMD} must have signals force, counter, "
                                     f"sample_counter, safe in this order, has {self._c_load_cmd.signal_names}")
            if self._c_load_sensor.signal_names != ("force", "counter"):
                raise HalConfigError(f"{self.dbc_path}: {can_codec.LOAD_SENSOR} must have signals force, counter "
                                     f"in this order, has {self._c_load_sensor.signal_names}")
            self._load_len = self._c_load_sensor.length
        for codec, wire in ((self._c_cmd_p, self.id_cmd_p), (self._c_cmd_n, self.id_cmd_n),
                            (self._c_sensors, self.id_sensors), (self._c_status, self.id_status)):
            if codec.frame_id != wire:
                log.warning("%s: DBC %s says ID %#x, can.ids says %#x; the configuration wins on the wire",
                            codec.name, self.dbc_path, codec.frame_id, wire)
        if self._c_sensors.signal_names != ("position", "p_P", "p_N", "counter"):
            raise HalConfigError(f"{self.dbc_path}: {can_codec.SENSORS} must have signals position, p_P, p_N, "
                                 f"counter in this order, has {self._c_sensors.signal_names}")
        for cc in (self._c_cmd_p, self._c_cmd_n):
            if cc.signal_names != ("voltage", "counter", "sample_counter", "safe"):
                raise HalConfigError(f"{self.dbc_path}: {cc.name} must have signals voltage, counter, "
                                     f"sample_counter, safe in this order, has {cc.signal_names}")
        self._sensor_len = self._c_sensors.length
        self._own_ids = frozenset((self.id_cmd_p, self.id_cmd_n, self.id_status)
                                  + ((self.id_load_cmd,) if self.load_enabled else ()))
        self.bus: can.BusABC | None = None
        self._reset_state()

    # --- state ----------------------------------------------------------------
    def _reset_state(self) -> None:
        # counter unwrapping, retransmissions, gaps, age and Measurement.t (hal/samples.py)
        self._samples = SampleTracker(self._sample_period, self.stale_after_s)
        self._answered = True           # a command was sent since the last read()
        self._last_cmd = (self.safe_voltage, self.safe_voltage, 1)
        self._load_ref = 0.0            # N, the load's reference sent with the next commands
        self._load_force = math.nan     # N, the newest load measurement (NaN: none yet)
        self._load_ts = 0.0             # its receive time (s, wall clock)
        self._load_counter = -1
        self._cmd_counter = 0
        self._cmd_counter_total = 0
        self._last_tx_error: Exception | None = None
        self._sent_last: dict[int, collections.deque] = {}   # last payloads sent per ID
        self._status_counter = 0
        self._next_status = 0.0
        self._tx_streak = 0
        self._pending: HalOperationError | None = None
        self._bad_times: collections.deque[float] = collections.deque()
        self._safe = False
        self._fault_kind = "none"
        self._state = can_codec.STATE_INIT
        # the bus's counters; counter_jumps, lost_samples, duplicate_samples, stale_reads and
        # max_age_ms are the tracker's (merged in by _stats, in this order)
        self._counts = dict.fromkeys((
            "rx_frames", "sensor_frames", "foreign_ids", "own_frames", "command_conflicts",
            "bad_length", "counter_jumps", "lost_samples", "duplicate_samples", "error_frames",
            "bus_off", "rx_errors", "tx_frames", "tx_failures", "tx_queue_full", "tx_errors",
            "tx_streak_max", "status_frames", "stale_reads", "drain_limit_hits", "bad_commands",
            "unanswered_samples", "faults", "load_frames", "load_bad_length", "load_counter_jumps",
            "load_stale_reads"), 0)
        self._counts["max_age_ms"] = 0.0

    def _stats(self) -> dict:
        st = dict(self._counts)
        st.update(self._samples.counts())
        return st

    @property
    def _t_anchor(self) -> float | None:
        """``Measurement.t`` of the first sample read, on the loop's clock (None before)."""
        return self._samples.t_anchor

    @property
    def fault_kind(self) -> str:
        """The last fault raised (``"none"`` if none)."""
        return self._fault_kind

    def _fault(self, kind: str, message: str, errno: int | None = None) -> None:
        """Record a fault to raise at the next call (the most severe one wins)."""
        self._counts["faults"] += 1
        err = HalOperationError(f"{self.channel}: {message}", kind=kind, errno=errno)
        if self._pending is None or _PRECEDENCE.index(kind) < _PRECEDENCE.index(self._pending.kind):
            self._pending = err

    def _raise_pending(self) -> None:
        err, self._pending = self._pending, None
        if err is not None:
            self._fault_kind = err.kind
            raise err

    def _on_error(self, err: HalError) -> None:
        # an error the template raised (a non-finite command, a translated exception): named
        # in the status frame, which the safe state that follows sends
        self._fault_kind = err.kind
        if err.kind == self.non_finite_kind:
            self._counts["bad_commands"] += 1

    # --- lifecycle (hooks of BenchBackend's template methods) ---------------------------
    def _open(self) -> None:
        self._reset_state()
        kwargs = dict(self.bus_options)
        if self.interface not in ("socketcan", "virtual", "udp_multicast"):
            kwargs.setdefault("bitrate", self.bitrate)
        try:
            self.bus = can.Bus(interface=self.interface, channel=self.channel,
                               receive_own_messages=self.receive_own_messages, **kwargs)
        except (can.CanInterfaceNotImplementedError, ValueError, TypeError) as exc:
            raise HalConfigError(f"can.interface {self.interface!r}, channel {self.channel!r}: {exc}") from None
        except (can.CanError, OSError) as exc:
            raise HalOperationError(f"cannot open CAN {self.interface} {self.channel}: {exc}",
                                    kind="can_open", errno=_errno(exc)) from None
        try:
            self._start()
        except BaseException:  # the template counts a failed open() as closed: release the bus
            self._shutdown_bus()
            raise

    def _start(self) -> None:
        """On the new bus: filters, the safe commands, the first sample (or the open fails)."""
        if self.interface == "socketcan" and self.kernel_filters:
            ids = (self.id_sensors, self.id_cmd_p, self.id_cmd_n)
            if self.load_enabled:
                ids += (self.id_load_sensor, self.id_load_cmd)
            self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        log.info("opened %s (%s), DBC %s, sensors %#x, commands %#x/%#x, status %#x",
                 self.channel, self.bus.channel_info, self.dbc_path, self.id_sensors, self.id_cmd_p,
                 self.id_cmd_n, self.id_status)
        self._send_commands(self.safe_voltage, self.safe_voltage, safe=1)
        self._send_status(time.monotonic())
        self._pending = None  # a failed initial safe frame shows again at the first write()
        # Wait for the first sample. Error frames now (a node alone on a bus sees ACK errors
        # until the others are up) are counted and logged; only bus-off fails open().
        deadline = time.monotonic() + self.open_timeout_s
        while self._samples.latest is None and self.open_timeout_s > 0:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            msg = self._recv(remaining)
            if msg is not None:
                self._handle(msg)
            err, self._pending = self._pending, None
            if err is not None:
                if err.kind == "bus_off":
                    self._fault_kind = err.kind
                    raise err
                log.warning("while opening: %s", err)
        if self._samples.latest is None and self.open_timeout_s > 0:
            self._fault_kind = "no_sensor"
            raise HalTimeoutError(f"{self.channel}: no sensor frame (ID {self.id_sensors:#x}) within "
                                  f"{self.open_timeout_s:g} s", kind="no_sensor")
        self._state = can_codec.STATE_RUNNING

    def _close(self) -> None:
        self._shutdown_bus()    # the template drove the safe state first

    def _shutdown_bus(self) -> None:
        bus, self.bus = self.bus, None
        if bus is None:
            return
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 - closing must not fail
            log.exception("shutting down %s", self.channel)

    def _safe_state(self) -> None:
        """The load's reference to 0 N (load.enabled: its frame first, safe flag set), both
        commands to ``safety.safe_voltage`` with the safe flag, in the same call; status
        SAFE/FAULTED."""
        self._load_ref = 0.0
        if self.bus is None:
            return
        self._safe = True
        self._state = can_codec.STATE_FAULTED if self._fault_kind != "none" else can_codec.STATE_SAFE
        try:
            self._send_commands(self.safe_voltage, self.safe_voltage, safe=1)
            self._send_status(time.monotonic())
        except Exception:  # noqa: BLE001 - must not raise
            log.exception("safe_state on %s", self.channel)
        self._pending = None if self._pending and self._pending.kind.startswith("tx") else self._pending

    # --- receive --------------------------------------------------------------------
    def _handle(self, msg: can.Message) -> bool:
        """Account for one received frame; True if it carried a new sample."""
        st = self._counts
        st["rx_frames"] += 1
        if msg.is_error_frame:
            st["error_frames"] += 1
            classes = error_classes(msg.arbitration_id)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                st["bus_off"] += 1
                self._fault("bus_off", f"bus-off (error frame {msg.arbitration_id:#x}, data {msg.data.hex()})")
            else:
                self._fault("can_error", f"CAN error frame: {', '.join(classes)} "
                                         f"(id {msg.arbitration_id:#x}, data {msg.data.hex()})")
            return False
        aid = msg.arbitration_id
        if aid == self.id_load_sensor and self.load_enabled and not msg.is_extended_id and not msg.is_remote_frame:
            self._handle_load(msg)
            return False
        if aid != self.id_sensors or msg.is_extended_id or msg.is_remote_frame:
            # (python-can's is_rx is False for every frame sent on this host, not only ours:
            # on vcan that is all of them, so own frames are told by their content)
            recent = self._sent_last.get(aid)
            if recent is not None and not msg.is_extended_id and bytes(msg.data) in recent:
                st["own_frames"] += 1       # own frame looped back (udp_multicast always does)
            elif aid in self._own_ids and not msg.is_extended_id:
                st["command_conflicts"] += 1
                st["foreign_ids"] += 1
            else:
                st["foreign_ids"] += 1
            return False
        data = msg.data
        if len(data) != self._sensor_len:
            st["bad_length"] += 1
            self._bad_frame(f"sensor frame of {len(data)} bytes, expected {self._sensor_len}")
            return False
        st["sensor_frames"] += 1
        values = self._c_sensors.decode(data)
        new, problem = self._samples.add(values, bytes(data), msg.timestamp or time.time(), values[3])
        if problem is not None:
            self._bad_frame(problem)
        return new

    def _handle_load(self, msg: can.Message) -> None:
        """One load measurement frame: the newest force (optional input: never a fault)."""
        st = self._counts
        if len(msg.data) != self._load_len:
            st["load_bad_length"] += 1
            return
        st["load_frames"] += 1
        force, counter = self._c_load_sensor.decode(msg.data)
        if self._load_counter >= 0 and (counter - self._load_counter) & 0xFF not in (0, 1):
            st["load_counter_jumps"] += 1
        self._load_counter = counter
        self._load_force = force
        self._load_ts = msg.timestamp or time.time()

    def _bad_frame(self, what: str) -> None:
        now = time.monotonic()
        q = self._bad_times
        q.append(now)
        horizon = now - self.bad_frames_window_s
        while q and q[0] < horizon:
            q.popleft()
        if len(q) > self._bad_limit:
            self._fault("bad_frames", f"{len(q)} bad sensor frames within {self.bad_frames_window_s:g} s "
                                      f"(limit {self.max_bad_frames_per_s:g}/s); last: {what}")

    def _recv(self, timeout: float):
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            self._counts["rx_errors"] += 1
            self._fault("rx_error", f"receive failed: {exc}", _errno(exc))
            return None

    def _drain(self) -> None:
        recv = self._recv
        handle = self._handle
        for _ in range(MAX_DRAIN):
            msg = recv(0.0)
            if msg is None:
                return
            handle(msg)
        self._counts["drain_limit_hits"] += 1

    def _sync(self, timeout: float) -> bool:
        # frames that queued up while the daemon was arming are old (and when the socket's
        # receive buffer filled, the kernel dropped the newest): drain them, then wait for one
        # that is fresh by the staleness rule the cycles use
        self._drain()
        deadline = time.monotonic() + max(0.0, timeout)
        samples = self._samples
        while samples.latest is None or samples.age(time.time()) > self.stale_after_s:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            msg = self._recv(min(left, 0.05))
            if msg is not None:
                self._handle(msg)
        return True

    def _wait_for_sample(self, timeout: float) -> bool:
        if self._samples.unread or self._pending is not None:
            return True
        if not self._answered:
            # The sample last read has had no command yet (the loop reads once when arming):
            # answer it with the last command, so that a node in lockstep sends the next one.
            self._counts["unanswered_samples"] += 1
            self._send_commands(*self._last_cmd)
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            msg = self._recv(max(0.0, deadline - time.monotonic()))
            if msg is not None and self._handle(msg):
                return True
            if self._pending is not None:
                return True
            if msg is None and time.monotonic() >= deadline:
                return False

    def _read(self, now: float) -> Measurement:
        self._drain()
        self._raise_pending()
        samples = self._samples
        if samples.latest is None:
            self._fault_kind = "no_sensor"
            raise HalOperationError(f"{self.channel}: no sensor frame yet", kind="no_sensor")
        t = samples.take(now, time.time())
        if t is None:
            self._counts["faults"] += 1
            self._fault_kind = "stale"
            raise HalOperationError(f"{self.channel}: newest sensor frame is {samples.last_age * 1e3:.1f} ms old "
                                    f"(can.stale_after_s = {self.stale_after_s * 1e3:g} ms)", kind="stale")
        position, p_P, p_N, _counter = samples.latest
        self._answered = False
        load = math.nan
        if self.load_enabled and self._load_counter >= 0:
            if time.time() - self._load_ts <= self.stale_after_s:
                load = self._load_force
            else:       # an old force is no measurement: NaN, counted (the load is optional)
                self._counts["load_stale_reads"] += 1
        return Measurement(t=t, seq=samples.seq, position=position, p_P=float(p_P), p_N=float(p_N),
                           load_force=load)

    # --- transmit -------------------------------------------------------------------
    def _send(self, arbitration_id: int, data: bytes) -> int:
        """0 sent, 1 queue full, 2 other error (counted; never raises)."""
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False),
                          timeout=self.tx_timeout_s)
        except (can.CanError, OSError) as exc:
            self._counts["tx_failures"] += 1
            if isinstance(exc, can.CanError) and _is_queue_full(exc):
                self._counts["tx_queue_full"] += 1
                return 1
            self._counts["tx_errors"] += 1
            self._last_tx_error = exc
            return 2
        self._counts["tx_frames"] += 1
        recent = self._sent_last.get(arbitration_id)
        if recent is None:
            recent = self._sent_last[arbitration_id] = collections.deque(maxlen=16)
        recent.append(data)
        return 0

    def _send_commands(self, u_P: float, u_N: float, safe: int) -> None:
        c = self._cmd_counter = (self._cmd_counter + 1) & 0xFF
        echo = self._samples.read_counter
        force = 0.0 if safe else self._load_ref
        try:
            d_l = self._c_load_cmd.encode(force, c, echo, safe) if self.load_enabled else None
            d_p = self._c_cmd_p.encode(u_P, c, echo, safe)
            d_n = self._c_cmd_n.encode(u_N, c, echo, safe)
        except (ValueError, OverflowError, TypeError):
            # the template lets finite voltages only through (and the safe value is finite):
            # kept for a command the codec refuses all the same
            self._counts["bad_commands"] += 1
            self._fault_kind = "bad_command"
            if not safe:
                self._safe_state()
            raise HalOperationError(f"unencodable command u_P={u_P!r}, u_N={u_N!r}", kind="bad_command") from None
        self._answered = True
        self._last_cmd = (u_P, u_N, safe)
        # the load's frame first: in a safe state it stops pushing no later than the valves close
        r = self._send(self.id_load_cmd, d_l) if d_l is not None else 0
        r |= self._send(self.id_cmd_p, d_p) | self._send(self.id_cmd_n, d_n)
        if r == 0:
            self._tx_streak = 0
            return
        if r & 2:
            self._fault("tx_error", f"transmit failed: {self._last_tx_error}", _errno(self._last_tx_error))
        self._tx_streak += 1
        if self._tx_streak > self._counts["tx_streak_max"]:
            self._counts["tx_streak_max"] = self._tx_streak
        if self._tx_streak >= self.max_tx_failures:
            self._fault("tx_queue_full", f"{self._tx_streak} writes in a row lost a command frame "
                                         f"(transmit queue full; can.max_tx_failures = {self.max_tx_failures})")

    def _send_status(self, mono: float) -> None:
        st = self._counts
        self._status_counter = (self._status_counter + 1) & 0xFF
        data = self._c_status.encode(
            self._state, self._status_counter,
            can_codec.FAULT_CODES.get(self._fault_kind, can_codec.FAULT_OTHER),
            min(st["tx_failures"], 255), min(st["bad_length"] + self._samples.counter_jumps, 255),
            min(st["error_frames"], 255), self._cmd_counter_total & 0xFFFF)
        if self._send(self.id_status, data) == 0:
            st["status_frames"] += 1
        self._next_status = mono + self.status_period_s

    def _write_load(self, force: float, now: float) -> None:
        # sent with the valves' commands in _write (one counter, the same sample echoed)
        self._load_ref = force

    def _write(self, u_P: float, u_N: float, now: float) -> None:
        """Send the commands: the load's reference (load.enabled), then the pair (and the
        heartbeat when due).

        After :meth:`safe_state`, commands equal to the safe value (and 0 N to the load) keep
        the safe flag (the loop holds the safe value after a fault); the first other command
        leaves the safe state (status RUNNING).
        """
        self._cmd_counter_total += 1
        mono = time.monotonic()
        safe = 0
        if self._safe:
            if u_P == self.safe_voltage and u_N == self.safe_voltage and self._load_ref == 0.0:
                safe = 1
            else:
                self._safe = False
                self._state = can_codec.STATE_RUNNING
                self._next_status = mono  # state change: heartbeat now
        self._send_commands(u_P, u_N, safe)
        if self.status_period_s > 0 and mono >= self._next_status:
            self._send_status(mono)
        self._raise_pending()


__all__ = ["SocketCanBackend", "error_classes"]

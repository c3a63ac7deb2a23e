"""The live view and the realtime status line, both in the MCAP writer process (never in the
1 kHz loop's process): the writer has every row already, and whatever this module costs or
does wrong stays out of the loop.

Live view (``live`` in the configuration, docs/live.md): a Foxglove WebSocket server
(foxglove-sdk, subprotocol ``foxglove.sdk.v1``) with

* every channel the writer puts in the MCAP file, advertised with the file's own schema
  (name, schema encoding, schema data) and message encoding, each message the same bytes
  with the same log time as in the file (``/epneu/cycle`` every cycle, ``/epneu/fault``).
  The writer registers them with :meth:`LiveView.channel` from its own encoding
  (:class:`~epneu_rt.record.cdr.CycleEncoding`: ``ros2msg`` schema, ``cdr`` messages) and
  hands each batch it wrote to :meth:`LiveView.publish` (the file first);
* :data:`STATUS_TOPIC` once a second: state, latched faults, counters, the last second's
  timing percentiles (JSON);
* :data:`RUN_TOPIC` at start and again whenever a client subscribes to it: the configuration,
  the design, the arming prediction (the file's metadata records, as one JSON message).

It never slows the writer for a client: the SDK queues at most :data:`BACKLOG` messages per
client and drops the oldest ones for a slow client (one warning line per client here); a
port that cannot be bound is one warning line and the run goes on without the live view.
An exception from the SDK while publishing switches the live view off (one warning line)
and the file is written as before (it is written first, message by message).

Status line: on a terminal (the daemon decides: realtime mode, stdout and stderr both
terminals), one line on stderr every :data:`LINE_PERIOD_S` seconds:
``t``, ``|sigma|``, ``u``, overruns and faults.

Log times are the file's: loop time ``t`` in ns from 0 (the file's ``clock`` metadata gives
the wall clock of ``t = 0``).

One job per module (issue 28 item 4): this one serves (the Foxglove server, its channels, the
SDK's log) and decides what goes where; what the status says is :mod:`.status`'s, the
forwarding to a serving daemon's bridge :mod:`.forward`'s, the datagrams' format (both ends)
:mod:`.datagrams`'.
"""
from __future__ import annotations

import json
import logging
import sys
import threading
import time
from typing import Any, Sequence

from . import datagrams
from .datagrams import clean_json
from .fields import CYCLE_TOPIC, FAULT_TOPIC
from .forward import Forward
from .status import STATUS_SCHEMA, StatusWatch, finite_number, status_line

__all__ = ["LiveView", "from_config", "STATUS_TOPIC", "RUN_TOPIC", "STATUS_SCHEMA", "RUN_SCHEMA",
           "STATUS_PERIOD_S", "LINE_PERIOD_S", "BACKLOG", "status_line", "Forward"]

log = logging.getLogger("epneu_rt.record.live")

STATUS_TOPIC = "/epneu/status"
RUN_TOPIC = "/epneu/run"
#: seconds between two /epneu/status messages
STATUS_PERIOD_S = 1.0
#: seconds between two terminal status lines
LINE_PERIOD_S = 5.0
#: messages queued per client before the oldest are dropped (~4 s of cycles at 1 kHz)
BACKLOG = 4096
RUN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "epneu_rt.Run",
    "description": "The run's configuration, design and arming prediction (the log's metadata)",
    "type": "object",
    "properties": {
        "recording": {"type": "object"}, "config": {"type": "object"}, "design": {"type": "object"},
        "arming": {"type": "object"}, "run": {"type": "object"},
    },
}


#: the SDK's per-message errors for a client whose connection broke (one per message still
#: queued for it: 20 957 lines when 200 stalled clients left, issue 25): one warning per client
_CLIENT_ERRORS = ("Error sending message to client ", "Error receiving from client ")
_MAX_CLIENTS_REMEMBERED = 10000


class _SdkLog(logging.Handler):
    """The SDK's own log records (Rust, through Python logging): a slow client's full queue
    becomes one warning per client, and so does a client's lost connection (the SDK logs an
    error for each message still queued for it); its other warnings and errors pass, named;
    the rest is dropped."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.slow: set = set()
        self.gone: set = set()

    @staticmethod
    def _remember(seen: set, client: str) -> bool:
        """True the first time ``client`` is seen (bounded: forgets all past a limit)."""
        if client in seen:
            return False
        if len(seen) >= _MAX_CLIENTS_REMEMBERED:
            seen.clear()
        seen.add(client)
        return True

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = record.getMessage()
        except Exception:
            return
        if "outbox for client" in msg and "full" in msg:
            client = msg.split("outbox for client", 1)[1].replace("full", "").strip()
            if self._remember(self.slow, client):
                log.warning("live view: client %s reads too slowly, the oldest messages to it are "
                            "dropped (the log file keeps every row)", client)
            return
        for prefix in _CLIENT_ERRORS:
            if msg.startswith(prefix):
                client, _, why = msg[len(prefix):].partition(": ")
                if self._remember(self.gone, client):
                    log.warning("live view: client %s: connection lost (%s); what was queued for it is "
                                "dropped, further errors for it are not logged", client, why)
                return
        if record.levelno >= logging.WARNING:
            log.log(record.levelno, "live view (foxglove-sdk): %s", msg)


class LiveView:
    """The writer process's live outputs: the Foxglove server (``server`` options or None)
    and/or the terminal status line. All methods are cheap when both are off."""

    def __init__(self, fields: Sequence[Sequence[str]], *, server: dict | None = None,
                 status_line: bool = False, metadata: dict | None = None, name: str = "epneu-rt",
                 out=None, services: list | None = None):
        """``server``: ``{"bind", "port"}`` to serve, or ``{"forward": path}`` to hand
        everything to a serving daemon's bridge process (:class:`Forward`), or None.
        ``services``: foxglove ``Service`` objects to offer (the bridge's)."""
        self.watch = StatusWatch(fields) if (server or status_line) else None
        self.show_line = bool(status_line)
        self.out = out if out is not None else sys.stderr
        self.metadata = metadata or {}
        self.server = None
        self.port = None
        self.url = None          # ws://bind:port once serving
        self._ctx = None
        self._channels: dict[str, Any] = {}
        self._status_log = self._run_log = None
        self._run_wanted = threading.Event()
        now = time.monotonic()
        self._next_status = now + STATUS_PERIOD_S
        self._next_line = now + LINE_PERIOD_S
        self._dead = False
        self.run_message = self._run_message()
        self.forward = None
        if server and server.get("forward"):
            self.forward = Forward(server["forward"])
            self._publish_run()
        elif server:
            self._start(server, name, services)

    # -- server -----------------------------------------------------------------------
    def _start(self, opts: dict, name: str, services: list | None = None) -> None:
        host, port = str(opts["bind"]), int(opts["port"])
        try:
            import foxglove
            from foxglove.websocket import ServerListener
        except ImportError as exc:
            log.warning("live view off: foxglove-sdk is not installed (the [live] extra: pip install "
                        "'epneu-rt[live]'; %s); the run records as usual", exc)
            return
        sdk = logging.getLogger("foxglove")
        if not any(isinstance(h, _SdkLog) for h in sdk.handlers):
            sdk.addHandler(_SdkLog())
            sdk.propagate = False
            sdk.setLevel(logging.INFO)
            for other in ("foxglove_py",):
                lg = logging.getLogger(other)
                lg.addHandler(sdk.handlers[-1])
                lg.propagate = False
                lg.setLevel(logging.INFO)
            try:
                foxglove.set_log_level("INFO")
            except Exception:   # pragma: no cover - only the first call counts
                pass
        wanted = self._run_wanted

        class _Listener(ServerListener):
            def on_subscribe(self, client, channel):
                if channel.topic == RUN_TOPIC:
                    wanted.set()        # the writer's loop sends it again (not from this thread)

        try:
            self._ctx = foxglove.Context()
            extra = {"services": services, "supported_encodings": ["json"]} if services else {}
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                server_listener=_Listener(), message_backlog_size=BACKLOG,
                                                **extra)
        except Exception as exc:
            why = str(exc).replace("FoxgloveError: ", "")
            log.warning("live view off: cannot serve on %s:%d (%s); the run goes on and records as usual",
                        host, port, why)
            self.server = self._ctx = None
            return
        self.port = self.server.port
        self.url = f"ws://{host}:{self.port}"
        self._status_log = self.channel(STATUS_TOPIC, "epneu_rt.Status", "jsonschema",
                                        json.dumps(STATUS_SCHEMA).encode(), "json")
        self._run_log = self.channel(RUN_TOPIC, "epneu_rt.Run", "jsonschema",
                                     json.dumps(RUN_SCHEMA).encode(), "json")
        self._publish_run()

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str):
        """Advertise ``topic`` (once: a rotated file registers it again) -> ``log(data, ns)``,
        or None when the live view is off (forwarding: the topic's datagram kind)."""
        if self.forward is not None:
            return _FORWARD_KIND.get(topic)
        if self.server is None or self._dead:
            return None
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            schema = foxglove.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data)) \
                if schema_encoding else None
            ch = foxglove.Channel(topic, schema=schema, message_encoding=message_encoding, context=self._ctx)
            self._channels[topic] = ch
        return ch.base.log

    def failed(self, exc: BaseException) -> None:
        if not self._dead:
            self._dead = True
            log.warning("live view off after an error in foxglove-sdk (%s: %s); the log file is unaffected",
                        type(exc).__name__, exc)

    def _publish(self, fn, msg: dict, ns: int) -> None:
        if fn is None or self._dead:
            return
        try:
            fn(json.dumps(clean_json(msg), separators=(",", ":")).encode(), ns)
        except Exception as exc:
            self.failed(exc)

    def _run_message(self) -> dict:
        msg = {}
        for name, value in self.metadata.items():
            if name == "config_yaml":
                continue
            try:
                msg[name] = {k: json.loads(v) for k, v in value.items()}
            except (ValueError, TypeError, AttributeError):
                msg[name] = value
        return msg

    def _publish_run(self, ns: int = 0) -> None:
        if self.forward is not None:
            self.forward.json(datagrams.RUN, self.run_message)
        else:
            self._publish(self._run_log, self.run_message, ns)

    def publish_status(self, msg: dict, ns: int) -> None:
        """A status message of the caller's own (the serve bridge's) on :data:`STATUS_TOPIC`."""
        self._publish(self._status_log, msg, ns)

    def run_asked(self) -> bool:
        """A client subscribed to :data:`RUN_TOPIC` since the last call."""
        if self._run_wanted.is_set():
            self._run_wanted.clear()
            return True
        return False

    # -- hooks from the writer ----------------------------------------------------------
    def publish(self, log_fn, payloads: Sequence[bytes], log_times: Sequence[int]) -> None:
        """Messages the file got (same bytes, same log times, ns) on a channel from
        :meth:`channel`. An SDK error switches the live view off; never the file's problem."""
        if log_fn is None or self._dead:
            return
        if self.forward is not None:
            self.forward.messages(log_fn, payloads, log_times)
            return
        try:
            for data, ns in zip(payloads, log_times):
                log_fn(data, ns)
        except Exception as exc:
            self.failed(exc)

    def rows(self, rows) -> None:
        if self.watch is not None:
            self.watch.rows(rows)

    def fault(self, payload: bytes) -> None:
        if self.watch is not None:
            self.watch.fault(payload)

    def tick(self, now: float | None = None) -> None:
        """Called from the writer's loop: the status message and the status line when due."""
        if self.watch is None:
            return
        now = time.monotonic() if now is None else now
        if self.forward is not None and self.forward.pending:
            self.forward.flush()
        if self.run_asked():
            self._publish_run()
        if now >= self._next_status:
            self._next_status = now + STATUS_PERIOD_S
            self._send_status()
        if self.show_line and now >= self._next_line:
            self._next_line = now + LINE_PERIOD_S
            try:
                self.out.write(self.watch.line() + "\n")
                self.out.flush()
            except (OSError, ValueError):
                self.show_line = False

    def _send_status(self, stopped: bool = False) -> None:
        msg = self.watch.status(stopped)     # also starts the next window (bounded memory)
        if self.forward is not None:
            self.forward.json(datagrams.LAST_STATUS if stopped else datagrams.STATUS, msg)
            return
        if self._status_log is None:
            return
        t = msg["t"]
        self._publish(self._status_log, msg, int(t * 1e9 + 0.5) if finite_number(t) and t > 0 else 0)

    def close(self, timeout: float = 1.0) -> bool:
        """The last status (state ``stopped``), then the server stops. False if the stop did
        not end within ``timeout`` (a client that stopped reading holds it): the caller should
        then end its process without waiting for the SDK."""
        if self.forward is not None:
            self._send_status(stopped=True)
            self.forward.close()
            return True
        if self.server is None:
            return True
        if self.watch is not None:
            self._send_status(stopped=True)
        server, self.server = self.server, None

        def stop():
            try:
                server.stop()
            except Exception:   # pragma: no cover
                pass

        th = threading.Thread(target=stop, name="live-view-stop", daemon=True)
        th.start()
        th.join(timeout)
        return not th.is_alive()


_FORWARD_KIND = {CYCLE_TOPIC: datagrams.CYCLES, FAULT_TOPIC: datagrams.FAULT}


def from_config(cfg: dict) -> LiveView:
    """The writer's :class:`LiveView` from its config frame (``live``: server options or
    None, ``status_line``: bool)."""
    return LiveView(cfg["fields"], server=cfg.get("live"), status_line=bool(cfg.get("status_line")),
                    metadata=cfg.get("metadata"), name="epneu-rt")

"""The live view of a serving daemon (``epneu-run --serve``; issue 16 item 4): one process
for the daemon's whole life, beside the 1 kHz loop's process, that serves the Foxglove
WebSocket protocol on ``live.bind``:``live.port``.

Why a process of its own: in a plain run the recorder's writer process serves the live view
(:mod:`epneu_rt.record.live`), but a serving daemon starts a writer per experiment and idles
without one, while a Foxglove user connects once and wants the daemon's state between
experiments too. Per-cycle publishing never runs in the loop's process (it would hold the GIL
the loop needs), so the experiments' writers forward what they would have served
(:class:`~epneu_rt.record.forward.Forward`: unix datagrams, never blocking) and this process
publishes it:

* ``/epneu/cycle`` and ``/epneu/fault``: each experiment's messages, the same bytes as in its
  file, advertised once with the same schema; log times are the wall clock (the experiment's
  loop time from the wall time of its first forwarded cycle), so they keep increasing across
  experiments where each file's loop time starts at 0 again;
* ``/epneu/status`` once a second: the daemon's state (``idle``, ``arming``, ``running``,
  ``stopping``, ``faulted``) and its whole ``status`` reply under ``serve``, with the running
  experiment's counters and timing percentiles (its writer's status message) when there is one;
* ``/epneu/run``: the running (or last) experiment's configuration, design and prediction;
* the control requests as **Foxglove services** (``/epneu/status``, ``/epneu/start``,
  ``/epneu/stop``, ``/epneu/reset``, ``/epneu/shutdown``; JSON in, the daemon's JSON reply out)
  when ``live.services`` allows them (:func:`services_allowed`). A service call is a request on
  the daemon's control socket (:func:`epneu_rt.serve_client.request`): the daemon's ``handle``
  stays the one authority, with the same validation and the same refusals (a refusal is a
  reply with ``ok: false``, not a service error; a service error means no daemon answered).

The daemon starts it (``python -m epneu_rt.record.bridge``, a JSON line of options on stdin,
``READY <url>`` or ``NOLIVE <reason>`` on stdout) and stops it with SIGTERM; it also ends by
itself when the daemon's process is gone.
"""
from __future__ import annotations

import ipaddress
import json
import logging
import os
import select
import signal
import socket
import sys
import threading
import time

from . import datagrams
from .cdr import CycleEncoding
from .fields import CYCLE_FIELDS, CYCLE_TOPIC, FAULT_TOPIC
from .live import STATUS_PERIOD_S, LiveView
from .writer import FAULT_SCHEMA
from ..serve_client import NoDaemon, request

log = logging.getLogger("epneu_rt.record.bridge")

#: the daemon's requests offered as services, and what each request's JSON may hold
SERVICE_REQUESTS = ("status", "start", "stop", "reset", "shutdown")
_START_SCHEMA = {
    "type": "object",
    "properties": {
        "set": {"type": "array", "items": {"type": "string"},
                "description": "overrides, dotted.key=value (as epneu-run --set)"},
        "duration": {"type": "number", "description": "the experiment's length, s (0 = until stopped)"},
    },
}
_EMPTY_SCHEMA = {"type": "object", "properties": {}}
_REPLY_SCHEMA = {"type": "object", "description": "the daemon's reply: ok, state, and a reason when refused "
                                                  "(as epneu-ctl --json prints it)"}
#: a service call waits this long for the daemon's reply (a start arms for seconds)
SERVICE_TIMEOUT_S = 600.0
#: the status poll's timeout
STATUS_TIMEOUT_S = 2.0
#: service calls a client may make: a burst of CALL_BURST, then CALL_RATE_HZ a second (token
#: bucket per client); all clients together: TOTAL_RATE_HZ. A call over either is refused at
#: once (a service error naming the limit) and never reaches the daemon's control socket, so a
#: flood over the WebSocket costs the daemon's loop nothing
CALL_RATE_HZ, CALL_BURST = 2.0, 5.0
TOTAL_RATE_HZ, TOTAL_BURST = 10.0, 20.0


class RateLimit:
    """Token buckets: one per key (``rate`` a second, ``burst`` at most) and one for all keys.
    ``allow(key, now)`` takes a token from both or from neither."""

    def __init__(self, rate=CALL_RATE_HZ, burst=CALL_BURST, total_rate=TOTAL_RATE_HZ, total_burst=TOTAL_BURST,
                 max_keys=10000):
        self.rate, self.burst, self.total_rate, self.total_burst = rate, burst, total_rate, total_burst
        self.max_keys = max_keys
        self._buckets = {}          # key -> (tokens, t)
        self._total = (total_burst, None)

    @staticmethod
    def _fill(tokens, t, now, rate, burst):
        return burst if t is None else min(burst, tokens + (now - t) * rate)

    def allow(self, key, now: float) -> bool:
        tokens, t = self._buckets.get(key, (self.burst, None))
        mine = self._fill(tokens, t, now, self.rate, self.burst)
        total = self._fill(*self._total, now, self.total_rate, self.total_burst)
        if mine < 1.0 or total < 1.0:
            self._buckets[key] = (mine, now)
            self._total = (total, now)
            return False
        if len(self._buckets) >= self.max_keys and key not in self._buckets:
            self._buckets.clear()   # bounded memory: forget who called (they start full again)
        self._buckets[key] = (mine - 1.0, now)
        self._total = (total - 1.0, now)
        return True


def services_allowed(setting, bind: str) -> bool:
    """``live.services``: ``false`` (the default) = never; ``auto`` = offered when the live
    view listens on a loopback address only (control stays on this machine, but any local user
    reaches it: the protocol has no authentication); ``true`` = offered on any address (control
    over the network, an explicit choice)."""
    if setting is True or setting is False:
        return setting
    if bind == "localhost":
        return True
    try:
        return ipaddress.ip_address(bind).is_loopback
    except ValueError:
        return False


def forward_path(control_socket: str) -> str:
    """Where the bridge receives the experiments' datagrams: beside the control socket."""
    folder, name = os.path.split(os.path.abspath(control_socket))
    return os.path.join(folder, f".{name}.live")


class Bridge:
    def __init__(self, opts: dict):
        self.control = opts["control"]
        self.ppid = int(opts.get("ppid") or os.getppid())
        self.enc = CycleEncoding()
        self.calls = RateLimit()
        self._calls_lock = threading.Lock()
        self._limited = set()        # clients warned about once
        self.refused_calls = 0
        services = self._services() if opts.get("services") else None
        self.lv = LiveView([list(f) for f in CYCLE_FIELDS],
                           server={"bind": opts["bind"], "port": opts["port"]},
                           metadata={}, name="epneu-rt --serve", services=services)
        self.url = self.lv.url
        self.services = bool(services) and self.url is not None
        self.sock = None
        self.cycle = self.fault = None
        self.base_ns = None          # wall ns of the running experiment's loop time 0
        self.exp_status = None       # the running experiment's last status (its writer's)
        self.received = self.published = 0
        self._stop = False
        if self.url is None:
            return
        fault_schema = json.dumps(FAULT_SCHEMA).encode()      # the files' own
        enc = self.enc
        self.cycle = self.lv.channel(CYCLE_TOPIC, enc.schema_name, enc.schema_encoding, enc.schema_data,
                                     enc.message_encoding)
        self.fault = self.lv.channel(FAULT_TOPIC, "epneu_rt.Fault", "jsonschema", fault_schema, "json")
        path = opts["forward"]
        try:
            os.unlink(path)    # stale: the daemon holds the control socket's lock beside it
        except FileNotFoundError:
            pass
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o177)           # 0600: only the daemon's user forwards
        try:
            s.bind(path)
        finally:
            os.umask(old)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock, self.path = s, path

    # -- services ------------------------------------------------------------------------
    def _services(self) -> list:
        import foxglove
        from foxglove.websocket import MessageSchema, Service, ServiceSchema

        def schema(name, body):
            return MessageSchema(encoding="json", schema=foxglove.Schema(
                name=name, encoding="jsonschema", data=json.dumps(body).encode()))

        out = []
        for kind in SERVICE_REQUESTS:
            body = _START_SCHEMA if kind == "start" else _EMPTY_SCHEMA
            out.append(Service(f"/epneu/{kind}", handler=self._handler(kind), schema=ServiceSchema(
                f"epneu_rt.{kind.capitalize()}", request=schema(f"epneu_rt.{kind.capitalize()}Request", body),
                response=schema("epneu_rt.Reply", _REPLY_SCHEMA))))
        return out

    def _handler(self, kind: str):
        control = self.control
        limit = self.calls
        guard = self._calls_lock

        def handle(req) -> bytes:
            client = getattr(req, "client_id", "?")
            with guard:
                ok = limit.allow(client, time.monotonic())
            if not ok:
                self.refused_calls += 1
                if client not in self._limited:
                    self._limited.add(client)
                    log.warning("service calls of client %s over the limit (%g a second, burst %g; all clients "
                                "%g a second): refused", client, CALL_RATE_HZ, CALL_BURST, TOTAL_RATE_HZ)
                raise RuntimeError(f"rate limited: at most {CALL_RATE_HZ:g} service calls a second per client "
                                   f"(burst {CALL_BURST:g}), {TOTAL_RATE_HZ:g} for all clients; try again")
            raw = bytes(req.payload or b"").strip()
            body = json.loads(raw) if raw else {}
            if not isinstance(body, dict):
                raise ValueError("a request is a JSON object, e.g. {} or {\"set\": [\"controller.tf=3\"]}")
            body["request"] = kind        # the service decides which request it is
            log.info("service call /epneu/%s from client %s", kind, client)
            return json.dumps(request(control, body, timeout=SERVICE_TIMEOUT_S)).encode()
        return handle

    # -- the loop ------------------------------------------------------------------------
    def stop(self, *_):
        self._stop = True

    def run(self) -> None:
        next_status = time.monotonic()
        while not self._stop:
            now = time.monotonic()
            if now >= next_status:
                next_status = now + STATUS_PERIOD_S
                self._status()
                if os.getppid() != self.ppid:
                    log.info("the daemon is gone: the live view ends")
                    return
            if self.lv.run_asked():
                self.lv._publish_run(self._wall_ns())
            r, _, _ = select.select([self.sock], [], [], max(0.0, min(0.1, next_status - time.monotonic())))
            if r:
                for _ in range(256):
                    try:
                        data = self.sock.recv(1 << 20, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        break
                    self._datagram(data)

    @staticmethod
    def _wall_ns() -> int:
        return time.time_ns()

    def _datagram(self, data: bytes) -> None:
        kind, body = datagrams.kind_of(data)
        if kind == datagrams.CYCLES:
            times, payloads = datagrams.read_cycles(body)
            n = len(payloads)
            if self.base_ns is None:
                self.base_ns = self._wall_ns() - times[0]
            self.received += n
            self.lv.publish(self.cycle, payloads, [self.base_ns + t for t in times])
            self.published += n
        elif kind == datagrams.FAULT:
            ns, payload = datagrams.read_fault(body)
            base = self.base_ns if self.base_ns is not None else self._wall_ns() - ns
            self.lv.publish(self.fault, (payload,), (base + ns,))
        elif kind == datagrams.RUN:
            self.lv.run_message = datagrams.read_json(body)
            self.base_ns = None          # a new experiment: its loop time starts at 0
            self.exp_status = None
            self.lv._publish_run(self._wall_ns())
        elif kind in (datagrams.STATUS, datagrams.LAST_STATUS):
            self.exp_status = None if kind == datagrams.LAST_STATUS else datagrams.read_json(body)

    def _status(self) -> None:
        try:
            reply = request(self.control, {"request": "status"}, timeout=STATUS_TIMEOUT_S)
        except (NoDaemon, OSError, ValueError) as exc:
            reply = {"ok": False, "state": "unreachable", "reason": str(exc)}
        msg = dict(self.exp_status or {})
        exp = reply.get("experiment") or {}
        msg.update(state=reply.get("state"), serve=reply, experiment=exp.get("id"))
        if "t" not in msg:
            msg["t"] = reply.get("time_s")
        self.lv.publish_status(msg, self._wall_ns())

    def close(self) -> None:
        self.lv.close()
        if self.sock is not None:
            self.sock.close()
            try:
                os.unlink(self.path)
            except OSError:
                pass


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    opts = json.loads(sys.stdin.readline())
    bridge = Bridge(opts)
    if bridge.url is None:
        sys.stdout.write("NOLIVE the live view could not serve (see the warning above)\n")
        sys.stdout.flush()
        return 0
    signal.signal(signal.SIGTERM, bridge.stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the daemon decides when this process ends
    sys.stdout.write(f"READY {bridge.url} services={'on' if bridge.services else 'off'}\n")
    sys.stdout.flush()
    try:
        bridge.run()
    finally:
        bridge.close()
        log.info("live view stopped: %d cycle messages received, %d published", bridge.received, bridge.published)
    return 0


if __name__ == "__main__":
    sys.exit(main())

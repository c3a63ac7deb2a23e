"""``epneu-run --config FILE --serve``: the daemon as a bench service.

The daemon opens the bench once, drives the safe value, sends READY=1 and keeps the one 1 kHz
loop (:class:`epneu_rt.runtime.loop.Runtime`) running for its whole life, as a sequence of
*segments* on the same open backend:

* an **idle** segment: ``serve.idle: hold`` (the default) a low-gain position hold where
  the segment found the piston (:mod:`epneu_rt.control.hold`: a valve's null offset would
  otherwise creep it into a stop), ``safe_value`` 0 V on both valves (u = 0); on a fault the
  safe value, 0 V (serve mode refuses a ``safety.safe_voltage`` other than 0, where that would
  not be the safe state); the supervisor checking every sample (pressures, stroke, position
  jumps, stale or frozen sensors, non-finite values, speed, the hold's error) and the systemd
  watchdog fed from its cycles; nothing is recorded; ``status`` reports its last sample and
  command;
* an **experiment** segment: the configured controller (with the request's overrides), its
  own recorder (one MCAP per experiment, ``<record.path stem>-<UTC start>-e<NNN>.mcap``) and
  its own summary beside it (``.summary.json``).

States: (``starting`` until the first idle cycle) ``idle -> arming -> running -> stopping -> idle``; any fault -> ``faulted`` (outputs
safe, the idle loop goes on) until an explicit ``reset``. A fault in an experiment stops it
(log closed, summary written) and the daemon idles faulted.

Requests come through :meth:`Server.handle` (``handle(request: dict) -> dict``: one JSON
object in, one out), which any thread may call: the control socket's event loop and its two
small pools of threads (:class:`ControlSocket`, a unix stream socket, ``serve.socket``, mode
0660; the loop's clock sleeps without the GIL so that they run, and they take SCHED_FIFO 1
where the loop has FIFO so that a thread holding the GIL is not preempted by ordinary
processes). An experiment may only lower the daemon's ``limits.*`` and may not loosen its
``record.on_error``; none arms within ``safety.stroke_margin`` of the stroke limit. The live view's
Foxglove services are clients of that socket (:class:`LiveBridge`, :mod:`epneu_rt.record.bridge`:
one process for the daemon's life that also publishes the state on /epneu/status and each
experiment's cycles, which its writer forwards). ``handle`` never
touches the bench: it changes the state under a lock and asks the loop to end its segment
(``Runtime.request_stop``); the main thread, which owns the loop, starts the next one. The
work of a ``start`` runs in the calling thread (overrides validated by the same schema as
``--set``, the controller built and designed on the latest idle sample) and in a worker
process (the arming prediction, seconds of compiled simulation that would hold the GIL),
while the idle loop keeps the bench safe. Refusals are replies (``ok: false`` and a
``reason``) and never change the state.

One loop for the daemon's life: the main thread runs one :class:`~epneu_rt.runtime.loop.Runtime`
from start to shutdown; a segment (:class:`~epneu_rt.runtime.segment.Segment`: a controller,
its supervisor, its recorder) is switched at a cycle boundary (``Runtime.switch``, applied at
the top of the next cycle, before its read), so a transition misses no cycle: ``status``'s
``transitions`` count the deadlines between one segment's last cycle and the next one's first,
which only an overrun of the loop itself (a stall) makes more than 0. The segment that ends
drives the safe value and records its stop row; the backend sees one continuous time.

The package, one job a module: :mod:`.bootstrap` (``serve_main``: checks, locks, the bench,
the loop), :mod:`.server` (the state machine: requests, arming, an experiment's end),
:mod:`.segments` (the idle and experiment segments), :mod:`.control_socket` (the socket),
:mod:`.live_bridge` (the live view's process), :mod:`.prediction` (the arming prediction's
worker process).
"""
from .bootstrap import serve_main
from .control_socket import ControlSocket
from .live_bridge import LiveBridge
from .segments import Experiment, IdleController, idle_controller, idle_segment
from .server import (DAEMON_KEYS, EXIT_CONFIG, EXIT_ERROR, EXIT_FAULT, EXIT_INCOMPLETE, EXIT_OK, REQUESTS,
                     Refused, Server)

__all__ = ["serve_main", "Server", "Refused", "ControlSocket", "LiveBridge", "Experiment", "IdleController",
           "idle_controller", "idle_segment", "DAEMON_KEYS", "REQUESTS", "EXIT_OK", "EXIT_ERROR", "EXIT_CONFIG",
           "EXIT_FAULT", "EXIT_INCOMPLETE"]

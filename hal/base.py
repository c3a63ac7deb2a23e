"""The hardware abstraction: one small contract, backends beside it.

A backend is the bench as the controller sees it: it produces the latest
:class:`Measurement` and accepts the two servo-distributor voltages and the
perturbation actuator's force reference (the load; 0 N where there is none). It knows
nothing of control. The loop calls, in this order and from one thread::

    hal.open()
    every cycle:  m = hal.read(now)      # latest sample (never blocks longer than a cycle)
                  ...estimate, control...
                  hal.write(u_P, u_N, now, load_force)   # valves + the load's force reference
                  ...record...
                  hal.after_cycle(now)   # optional background work (the sim's plant)
    on a fault:   hal.safe_state()       # every output to the safe value (load 0 N first), idempotent
    hal.close()                          # idempotent; implies safe_state()

``now`` is the loop's clock in seconds (wall clock since start in realtime
mode, simulated time in fast mode); backends that simulate the world advance
their model to ``now`` (ros2_control's ``read(time, period)``).

Template methods (python-can's ``BusABC.recv`` around ``_recv_internal``): the
public methods of :class:`BenchBackend` hold the contract once for every backend
and are not overridden; a backend fills in only the underscored hooks:

==================  =====================  ==================================================
public (template)   hook (backend)         what the template adds
==================  =====================  ==================================================
open()              _open()                no-op when already open; marks it open on success
read(now)           _read(now)             open first; the hook must return a Measurement
write(u_P, u_N,     _write_load(f, now),   open first; a non-finite (or non-numeric) command
  now, load_force)  _write(u_P, u_N, now)  never reaches the hooks: safe_state(), then
                                           HalOperationError ``non_finite_kind``; the load's
                                           hook (default: nothing) before the valves'
                                           hook
safe_state()        _safe_state()          never raises (a failure is logged and counted);
                                           nothing to drive before open()
close()             _close()               idempotent; safe_state() first, always; a failed
                                           release raises, closed all the same
after_cycle(now)    _after_cycle(now)      open first; optional hook (default: nothing)
wait_for_sample(t)  _wait_for_sample(t)    open first; optional hook (default:
                                           NotImplementedError, passed on as is); must
                                           return a bool
stats()             _stats()               the template's counters (``hal_*``) merged in
==================  =====================  ==================================================

Errors: every template method raises only :class:`HalError` (and
NotImplementedError for an optional feature the backend lacks). A HalError
from a hook passes through unchanged (the backend named its ``kind``); any
other exception becomes a :class:`HalOperationError` of kind
``"backend_error"`` whose message names the original (``__cause__`` keeps
it; an OSError's ``errno`` is kept as the error's ``errno``). Errors the
template itself raises (contract, non-finite command, translated exceptions)
are also handed to the backend's :meth:`BenchBackend._on_error` first, so
that a backend reporting its state on the bus (the CAN status frame) can name
them. After any error the caller drives :meth:`BenchBackend.safe_state` (the
loop does); the template does so itself only for a non-finite command.

Counters in :meth:`BenchBackend.stats` (``hal_`` + name): ``opens``, ``reads``,
``writes``, ``safe_states``, ``closes``, ``after_cycles``, ``waits`` (calls,
contract failures included), ``errors`` (HalErrors raised out of any template
method), ``backend_errors`` (of those, translated exceptions),
``non_finite_commands``, ``safe_state_failures`` (swallowed).

Compiled (setup.py, Cython), :class:`Measurement` and :class:`BenchBackend` are C
types (hal/base.pxd): the template's state is C fields, so the checks and counters
cost the 1 kHz cycle little more than the extra call into the hook.
"""
from __future__ import annotations

import logging
import math

import cython

if cython.compiled:  # C's isfinite on a C double: no Python call per command
    from cython.cimports.libc.math import isfinite
else:
    from math import isfinite

NAN = math.nan

log = logging.getLogger("epneu.hal")


class HalError(Exception):
    """Base of every error a backend raises. ``kind`` is a short fault name (the loop
    latches it); ``errno`` the OS error number where an OSError caused it, else None.

    Hierarchy::

        HalError                     kind "hal"
        +-- HalConfigError           (also ValueError) unusable configuration: "hal_config"
        +-- HalOperationError        the device, the bus or the backend failed: "hal_operation"
            +-- HalStateError        called out of order (read before open): "not_open"
            +-- HalTimeoutError      (also TimeoutError) nothing arrived in time: "timeout"
    """

    kind = "hal"

    def __init__(self, message: str, kind: str | None = None, *, errno: int | None = None):
        super().__init__(message)
        if kind is not None:
            self.kind = kind
        self.errno = errno


class HalConfigError(HalError, ValueError):
    """The backend's configuration is unusable (raised at construction/open)."""

    kind = "hal_config"


class HalOperationError(HalError):
    """The bus or device failed during operation (bus-off, send failure...), or the
    backend broke the contract (kind ``"backend_error"``)."""

    kind = "hal_operation"


class HalStateError(HalOperationError):
    """A method called in the wrong state (read/write/after_cycle/wait_for_sample
    before open() or after close())."""

    kind = "not_open"


class HalTimeoutError(HalOperationError, TimeoutError):
    """Nothing arrived in time (e.g. no sensor frame while opening: kind ``"no_sensor"``)."""

    kind = "timeout"


class Measurement:
    """One sensor sample.

    Units: position m, velocity m/s, acceleration m/s^2, pressures Pa (absolute),
    ``t`` s on the backend's clock (the sample's own timestamp, used for
    staleness). ``velocity``/``acceleration`` are NaN when the bench does not
    measure them (the normal case); a simulated ideal sensor fills them.
    ``seq`` increases by one per new sample; a repeated ``seq`` means no new
    sample arrived since the last read. ``true_position`` is the simulated
    plant's true position (NaN on hardware): for metrics only, never used by the
    controller. ``load_force`` is the force the perturbation actuator applies to the
    carriage, N (its load cell or its controller's estimate; the simulated world's true
    force), NaN where no load measurement is there (no load actuator, or none received).

    A plain record with fixed fields (compiled, a C struct: hal/base.pxd).
    """

    __slots__ = ("t", "seq", "position", "p_P", "p_N", "velocity", "acceleration", "true_position", "load_force")

    def __init__(self, t: float, seq: int, position: float, p_P: float, p_N: float,
                 velocity: float = NAN, acceleration: float = NAN, true_position: float = NAN,
                 load_force: float = NAN):
        self.t = t
        self.seq = seq
        self.position = position
        self.p_P = p_P
        self.p_N = p_N
        self.velocity = velocity
        self.acceleration = acceleration
        self.true_position = true_position
        self.load_force = load_force

    def _fields(self) -> tuple:
        return (self.t, self.seq, self.position, self.p_P, self.p_N, self.velocity, self.acceleration,
                self.true_position, self.load_force)

    def __repr__(self) -> str:
        return ("Measurement(t=%r, seq=%r, position=%r, p_P=%r, p_N=%r, velocity=%r, acceleration=%r, "
                "true_position=%r, load_force=%r)" % self._fields())

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        # field by field, NaN equal to NaN (an unmeasured velocity is the same in both)
        return all(a == b or (a != a and b != b) for a, b in zip(self._fields(), other._fields()))

    __hash__ = None


_COUNTERS = ("opens", "reads", "writes", "safe_states", "closes", "after_cycles", "waits", "errors",
             "backend_errors", "non_finite_commands", "safe_state_failures")


class BenchBackend:
    """A bench. Subclasses fill in the hooks (``_open``, ``_read``, ``_write``,
    ``_safe_state``, ``_close``; optional ``_after_cycle``, ``_wait_for_sample``, ``_stats``,
    ``_on_error``) and leave the public methods alone: see the module doc.

    A subclass need not call ``BenchBackend.__init__``: the template's state (``_hal_open``,
    the ``_hal_*`` counters) starts closed and at zero by itself. Compiled, the class is a
    C type (hal/base.pxd) and that state C fields: the template costs the 1 kHz cycle a few
    field updates, not dictionary look-ups. Subclasses are ordinary Python classes.
    """

    #: registry name, set by subclasses
    name = "abstract"
    #: True if the backend can run in simulated time (``loop.mode: fast``)
    supports_fast = False
    #: ``kind`` of the HalOperationError a non-finite command raises
    non_finite_kind = "non_finite_command"

    # --- hooks ------------------------------------------------------------------
    def _open(self) -> None:
        """Acquire the device and drive the outputs to the safe value. Required."""
        raise NotImplementedError(f"backend {self.name!r} has no _open()")

    @cython.annotation_typing(False)  # compiled: C-dispatched hooks (hal/base.pxd), the objects as given
    def _read(self, now: float) -> Measurement:
        """The latest measurement (may be the same sample as last time). Required."""
        raise NotImplementedError(f"backend {self.name!r} has no _read()")

    @cython.annotation_typing(False)  # compiled: C-dispatched hooks (hal/base.pxd), the objects as given
    def _write(self, u_P: float, u_N: float, now: float) -> None:
        """Command the two servo-distributors, in volts (finite: the template checked). Required."""
        raise NotImplementedError(f"backend {self.name!r} has no _write()")

    @cython.annotation_typing(False)  # compiled: C-dispatched hooks (hal/base.pxd), the objects as given
    def _write_load(self, force: float, now: float) -> None:
        """Command the perturbation actuator's force reference, N (finite: the template
        checked), in the same cycle and just before :meth:`_write`. Default: nothing (a bench
        without a load actuator; the loop then passes 0 N)."""

    def _safe_state(self) -> None:
        """Drive every output to the safe value now (only called while open): the load's
        reference to 0 N first (where the backend drives a load), then both valves. Required."""
        raise NotImplementedError(f"backend {self.name!r} has no _safe_state()")

    def _close(self) -> None:
        """Release the device (only called while open, after _safe_state()). Required."""
        raise NotImplementedError(f"backend {self.name!r} has no _close()")

    @cython.annotation_typing(False)  # compiled: C-dispatched hooks (hal/base.pxd), the objects as given
    def _after_cycle(self, now: float) -> None:
        """Work once the cycle's command is out (see :meth:`after_cycle`). Default: nothing."""

    def _wait_for_sample(self, timeout: float) -> bool:
        """Block until a new sample arrives; False on timeout. Default: not supported."""
        raise NotImplementedError(f"backend {self.name!r} cannot trigger the loop on samples")

    def _sync(self, timeout: float) -> bool:
        """Get ready for the first cycle (see :meth:`sync`). Default: nothing to do."""
        return True

    def _stats(self) -> dict:
        """The backend's own counters. Default: none."""
        return {}

    def _on_error(self, err: HalError) -> None:
        """Told of each error the template raises itself (contract, non-finite command, a
        translated exception), before any safe state it drives. Default: nothing."""

    # --- template methods -----------------------------------------------------------
    def open(self) -> None:
        """Acquire the device (no-op when open). After open() the outputs are at the safe value."""
        self._hal_opens += 1
        if self._hal_open:
            return
        try:
            self._open()
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("open", exc) from exc
        self._hal_open = True

    @cython.annotation_typing(False)  # compiled: the caller's objects, passed on unconverted
    def read(self, now: float) -> Measurement:
        """The latest measurement (may be the same sample as last time: same ``seq``)."""
        self._hal_reads += 1
        if not self._hal_open:
            raise self._not_open("read")
        try:
            m = self._read(now)
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("read", exc) from exc
        if not isinstance(m, Measurement):  # the compiled stages take nothing else
            raise self._template_error(HalOperationError(
                f"{self.name} backend: read() returned {type(m).__name__}, not hal.base.Measurement",
                kind="backend_error"))
        return m

    @cython.annotation_typing(False)  # compiled: the caller's objects, passed on unconverted
    def write(self, u_P: float, u_N: float, now: float, load_force: float = 0.0) -> None:
        """Command the two servo-distributors, in volts, and the perturbation actuator's force
        reference ``load_force``, N (0 N, the load's safe value, when the bench has no load
        actuator or the load is not commanded): the load first, then the valves, in the same
        call. A non-finite command (any of the three) is not passed on: the outputs go to the
        safe state, then HalOperationError (``non_finite_kind``)."""
        self._hal_writes += 1
        if not self._hal_open:
            raise self._not_open("write")
        try:
            finite = isfinite(u_P) and isfinite(u_N) and isfinite(load_force)
        except (TypeError, OverflowError):  # not a number (or beyond a double): no voltage either
            finite = False
        if not finite:
            self._hal_non_finite_commands += 1
            err = self._template_error(HalOperationError(
                f"{self.name} backend: non-finite command u_P={u_P!r}, u_N={u_N!r}, load_force={load_force!r}",
                kind=self.non_finite_kind))
            self.safe_state()
            raise err
        try:
            self._write_load(load_force, now)
            self._write(u_P, u_N, now)
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("write", exc) from exc

    def safe_state(self) -> None:
        """Drive every output to the safe value now (the load's reference to 0 N, both valves
        to the safe voltage; idempotent). Never raises: a failure is
        logged and counted (``hal_safe_state_failures``). Before open(): nothing to drive."""
        self._hal_safe_states += 1
        if not self._hal_open:
            return
        try:
            self._safe_state()
        except Exception:  # noqa: BLE001 - the one call that must always return
            self._hal_safe_state_failures += 1
            log.exception("%s backend: safe_state() failed", self.name)

    def close(self) -> None:
        """Release the device; idempotent; the outputs are driven safe first, always (a
        failing safe state does not stop the release). Raises HalError if the release fails
        (the backend counts as closed all the same)."""
        self._hal_closes += 1
        if not self._hal_open:
            return
        self.safe_state()
        self._hal_open = False
        try:
            self._close()
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("close", exc) from exc

    @cython.annotation_typing(False)  # compiled: the caller's objects, passed on unconverted
    def after_cycle(self, now: float) -> None:
        """Work the backend may do once the cycle's command is out (the loop calls it after
        recording, outside the measured read-to-write time). Default: nothing. The sim
        backend integrates its plant over the coming period here: that cost belongs to the
        simulated world, which a real bench does not charge to the daemon."""
        self._hal_after_cycles += 1
        if not self._hal_open:
            raise self._not_open("after_cycle")
        try:
            self._after_cycle(now)
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("after_cycle", exc) from exc

    @cython.annotation_typing(False)  # compiled: the caller's objects, passed on unconverted
    def sync(self, timeout: float) -> bool:
        """Called once, right before the first cycle (after arming, the prediction and the
        recorder's start, which may take seconds): drop what queued up meanwhile and wait up
        to ``timeout`` s for a fresh sample. False if none came (the first read then reports
        the bench as it is, e.g. stale)."""
        if not self._hal_open:
            raise self._not_open("sync")
        try:
            got = self._sync(timeout)
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("sync", exc) from exc
        return bool(got)

    @cython.annotation_typing(False)  # compiled: the caller's objects, passed on unconverted
    def wait_for_sample(self, timeout: float) -> bool:
        """Block until a new sample arrives (``loop.trigger: sensor_frame``).

        Returns False on timeout. Optional: raises NotImplementedError where
        the backend has no notion of arriving samples.
        """
        self._hal_waits += 1
        if not self._hal_open:
            raise self._not_open("wait_for_sample")
        try:
            got = self._wait_for_sample(timeout)
        except NotImplementedError:     # an optional feature the backend lacks: said as is
            raise
        except HalError:
            self._hal_errors += 1
            raise
        except Exception as exc:
            raise self._translated("wait_for_sample", exc) from exc
        if got is not True and got is not False:
            raise self._template_error(HalOperationError(
                f"{self.name} backend: wait_for_sample() returned {type(got).__name__}, not bool",
                kind="backend_error"))
        return got

    def stats(self) -> dict:
        """The backend's counters (frames, errors...) and the template's (``hal_*``)."""
        try:
            own = self._stats()
        except Exception as exc:  # noqa: BLE001 - the summary must still be written
            own = {}
            log.error("%s backend: _stats() failed: %s: %s", self.name, type(exc).__name__, exc)
        out = dict(own)
        for name in _COUNTERS:
            out["hal_" + name] = getattr(self, "_hal_" + name)
        return out

    @property
    def is_open(self) -> bool:
        """True between a successful open() and close()."""
        return self._hal_open

    # --- error paths (cold) --------------------------------------------------------------
    def _template_error(self, err: HalError) -> HalError:
        """Count an error the template raises itself and tell the backend (see _on_error)."""
        self._hal_errors += 1
        try:
            self._on_error(err)
        except Exception:  # noqa: BLE001 - the error being raised is the one that matters
            log.exception("%s backend: _on_error() failed", self.name)
        return err

    def _not_open(self, op: str) -> HalError:
        return self._template_error(HalStateError(f"{self.name} backend: {op}() before open()"))

    def _translated(self, op: str, exc: Exception) -> HalError:
        """A non-HalError from a hook, as HalOperationError "backend_error" (errno kept)."""
        self._hal_backend_errors += 1
        return self._template_error(HalOperationError(
            f"{self.name} backend: {op}() failed: {type(exc).__name__}: {exc}", kind="backend_error",
            errno=exc.errno if isinstance(exc, OSError) else None))

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
        return False


if not cython.compiled:  # compiled, these are C fields (hal/base.pxd), zero from allocation
    BenchBackend._hal_open = False
    for _name in _COUNTERS:
        setattr(BenchBackend, "_hal_" + _name, 0)
    del _name

"""The hardware abstraction: one small contract, backends beside it.

A backend is the bench as the controller sees it: it produces the latest
:class:`Measurement` and accepts the two servo-distributor voltages. It knows
nothing of control. The loop calls, in this order and from one thread::

    hal.open()
    every cycle:  m = hal.read(now)      # latest sample (never blocks longer than a cycle)
                  ...estimate, control...
                  hal.write(u_P, u_N, now)
                  ...record...
                  hal.after_cycle(now)   # optional background work (the sim's plant)
    on a fault:   hal.safe_state()       # both outputs to the safe value, idempotent
    hal.close()                          # idempotent; implies safe_state()

``now`` is the loop's clock in seconds (wall clock since start in realtime
mode, simulated time in fast mode); backends that simulate the world advance
their model to ``now`` (ros2_control's ``read(time, period)``).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod

NAN = math.nan


class HalError(Exception):
    """Base of every error a backend raises. ``kind`` is a short fault name."""

    kind = "hal"

    def __init__(self, message: str, kind: str | None = None):
        super().__init__(message)
        if kind is not None:
            self.kind = kind


class HalConfigError(HalError, ValueError):
    """The backend's configuration is unusable (raised at construction/open)."""

    kind = "hal_config"


class HalOperationError(HalError):
    """The bus or device failed during operation (bus-off, send failure...)."""

    kind = "hal_operation"


class Measurement:
    """One sensor sample.

    Units: position m, velocity m/s, acceleration m/s^2, pressures Pa (absolute),
    ``t`` s on the backend's clock (the sample's own timestamp, used for
    staleness). ``velocity``/``acceleration`` are NaN when the bench does not
    measure them (the normal case); a simulated ideal sensor fills them.
    ``seq`` increases by one per new sample; a repeated ``seq`` means no new
    sample arrived since the last read. ``true_position`` is the simulated
    plant's true position (NaN on hardware): for metrics only, never used by the
    controller.

    A plain record with fixed fields (compiled, a C struct: hal/base.pxd).
    """

    __slots__ = ("t", "seq", "position", "p_P", "p_N", "velocity", "acceleration", "true_position")

    def __init__(self, t: float, seq: int, position: float, p_P: float, p_N: float,
                 velocity: float = NAN, acceleration: float = NAN, true_position: float = NAN):
        self.t = t
        self.seq = seq
        self.position = position
        self.p_P = p_P
        self.p_N = p_N
        self.velocity = velocity
        self.acceleration = acceleration
        self.true_position = true_position

    def _fields(self) -> tuple:
        return (self.t, self.seq, self.position, self.p_P, self.p_N, self.velocity, self.acceleration,
                self.true_position)

    def __repr__(self) -> str:
        return ("Measurement(t=%r, seq=%r, position=%r, p_P=%r, p_N=%r, velocity=%r, acceleration=%r, "
                "true_position=%r)" % self._fields())

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        # field by field, NaN equal to NaN (an unmeasured velocity is the same in both)
        return all(a == b or (a != a and b != b) for a, b in zip(self._fields(), other._fields()))

    __hash__ = None


class BenchBackend(ABC):
    """Abstract bench. Subclasses fill in the five methods; see module doc."""

    #: registry name, set by subclasses
    name = "abstract"
    #: True if the backend can run in simulated time (``loop.mode: fast``)
    supports_fast = False

    @abstractmethod
    def open(self) -> None:
        """Acquire the device. After open() the outputs are at the safe value."""

    @abstractmethod
    def read(self, now: float) -> Measurement:
        """Return the latest measurement (may be the same sample as last time)."""

    @abstractmethod
    def write(self, u_P: float, u_N: float, now: float) -> None:
        """Command the two servo-distributors, in volts."""

    @abstractmethod
    def safe_state(self) -> None:
        """Drive both outputs to the safe value now. Must not raise."""

    @abstractmethod
    def close(self) -> None:
        """Release the device; idempotent; leaves outputs safe."""

    def after_cycle(self, now: float) -> None:
        """Work the backend may do once the cycle's command is out (the loop calls it after
        recording, outside the measured read-to-write time). Default: nothing. The sim
        backend integrates its plant over the coming period here: that cost belongs to the
        simulated world, which a real bench does not charge to the daemon."""

    def wait_for_sample(self, timeout: float) -> bool:
        """Block until a new sample arrives (``loop.trigger: sensor_frame``).

        Returns False on timeout. Optional: raises NotImplementedError where
        the backend has no notion of arriving samples.
        """
        raise NotImplementedError(f"backend {self.name!r} cannot trigger the loop on samples")

    def stats(self) -> dict:
        """Counters for the summary (frames, errors...). Default: none."""
        return {}

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

"""``sim`` backend: the bench as software (plant-in-the-loop).

The backend is the HAL side of a simulated world it is handed (see :class:`World`;
``epneu_rt.sim.world`` builds one from the configuration: the plant of eq. (1) with the
bench's flow polynomials, the external force, the sensors and any injected faults). It
keeps the HAL's contract and the loop's time: the world is advanced to ``now`` with the
last command held (zero-order hold) before it is sampled, so the backend runs unchanged in
wall-clock and in simulated time. ``after_cycle(now)`` integrates the coming period and,
where the world allows it (``World.sample_ahead``), takes the next sample (a real bench's
sensor node has its frame ready before the deadline), so ``read`` only hands it over; a
read at another time (arming, a late cycle) advances and samples on the spot. A gap longer
than 1.5 periods (an overrun in realtime mode) is integrated in pieces of at most one
period, so that the integrator's sub-step stays what the world promises.

It fills in :class:`~hal.base.BenchBackend`'s hooks only (``_open``, ``_read``, ...); the
public template methods there check the order of calls and the commands' finiteness, and
translate errors. ``samples``/``commands`` count the hooks' reads and accepted writes.

Limits: one world, one process; no CAN timing.
"""
from __future__ import annotations

import math
from typing import Protocol

import cython

from .base import BenchBackend, HalConfigError, Measurement


class World(Protocol):
    """What the sim backend needs of a simulated bench.

    ``t``: the world's time (s). ``advance(duration, u)``: integrate with the command
    ``u`` (V, u = u_P = -u_N) held. ``sample(seq)``: the sensors' reading now, with that
    sequence number (a world may return an earlier sample again: a dropout).
    ``sample_ahead``: False if sampling must happen at read time (fault injection that
    acts on the reader's thread). ``reset()``: back to the initial state. ``stats()``:
    counters for the summary. Optional: ``command_load(force)``: the perturbation actuator's
    force reference (N), held until the next one (a world without a commanded load ignores it).
    """

    t: float
    sample_ahead: bool

    def reset(self) -> None: ...

    def advance(self, duration: float, u: float) -> None: ...

    def sample(self, seq: int) -> Measurement: ...

    def stats(self) -> dict: ...


class WorldBase:
    """An optional base for a world's class: compiled (hal/sim.pxd), the backend's calls into a
    world derived from it are C calls with C doubles, not Python calls. ``now()`` is the
    world's time (``t``). Any other object with the :class:`World` protocol works as well
    (through :class:`ProtocolWorld`); Python subclasses may override the methods as usual."""

    @cython.annotation_typing(False)
    def now(self) -> float:
        return self.t

    @cython.annotation_typing(False)
    def advance(self, duration: float, u: float) -> None:
        raise NotImplementedError(f"{type(self).__name__} has no advance()")

    @cython.annotation_typing(False)
    def sample(self, seq: int) -> Measurement:
        raise NotImplementedError(f"{type(self).__name__} has no sample()")

    @cython.annotation_typing(False)
    def command_load(self, force: float) -> None:
        """The load's force reference, N, held from now on. Default: ignored (no commanded load)."""


class ProtocolWorld(WorldBase):
    """A world that is not a :class:`WorldBase`, seen as one: its own methods, called."""

    def __init__(self, world):
        self.world = world

    def now(self):
        return self.world.t

    @cython.annotation_typing(False)
    def advance(self, duration, u):
        self.world.advance(duration, u)

    @cython.annotation_typing(False)
    def sample(self, seq):
        return self.world.sample(seq)

    @cython.annotation_typing(False)
    def command_load(self, force):
        command = getattr(self.world, "command_load", None)
        if command is not None:
            command(force)


def as_world_base(world) -> WorldBase:
    """``world`` itself if it is a :class:`WorldBase`, else a :class:`ProtocolWorld` over it."""
    return world if isinstance(world, WorldBase) else ProtocolWorld(world)


class SimBackend(BenchBackend):
    """The HAL over a simulated world. ``period``: the loop period (s) the world is
    advanced by in ``after_cycle``."""

    name = "sim"
    supports_fast = True
    # Compiled, the class is a C type (hal/sim.pxd): the cycle's state is C fields and the
    # world (a WorldBase) is called in C. It keeps an instance dict: callers may still set
    # attributes, e.g. replace a method on the instance.

    def __init__(self, world: World, period: float):
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise HalConfigError(f"sim backend: period must be a positive number of seconds, got {period!r}")
        for attr in ("reset", "advance", "sample"):
            if not callable(getattr(world, attr, None)):
                raise HalConfigError(f"sim backend: the world has no {attr}() ({type(world).__name__})")
        self.world = world
        self._world = as_world_base(world)   # the same world, as the C calls see it
        self._period = float(period)
        self._max_gap = 1.5 * self._period
        self._u = 0.0       # the command held (V); 0 = the safe value, also before open()
        self._f_load = 0.0  # the load's force reference held (N); 0 = its safe value
        self.reset_counters()

    def reset_counters(self):
        self.samples = 0
        self.commands = 0

    # --- hooks (the template methods of BenchBackend hold the contract) -----------
    def _open(self) -> None:
        self.world.reset()
        self._ahead = bool(getattr(self.world, "sample_ahead", True))
        self._u = 0.0
        self._f_load = 0.0
        self._world.command_load(0.0)
        self._seq = 0
        self._next = None   # the sample for the next read, taken after the last cycle

    def _advance_to(self, target: float) -> None:
        """Integrate the world to ``target`` with the command held (ZOH)."""
        world = self._world
        gap = target - world.now()
        if gap < 1e-9:  # already there (after_cycle did it); float residue is not a step
            return
        if gap > self._max_gap:
            n = int(math.ceil(gap / self._period))
            end = world.now() + gap
            piece = gap / n
            for _ in range(n - 1):
                world.advance(piece, self._u)
            world.advance(end - world.now(), self._u)
        else:
            world.advance(gap, self._u)

    @cython.annotation_typing(False)
    def _after_cycle(self, now: float) -> None:
        # the command written at `now` holds over the coming period; the world, not the loop,
        # integrates it, and the sensors sample the result
        self._advance_to(now + self._period)
        if self._ahead:
            self._next = self._world.sample(self._seq + 1)

    @cython.annotation_typing(False)
    def _read(self, now: float) -> Measurement:
        m = self._next
        self._next = None
        if m is None or now - self._world.now() > 1e-9:   # no sample ready for `now` (arming, a late cycle)
            self._advance_to(now)
            m = self._world.sample(self._seq + 1)
        self._seq = m.seq
        self.samples += 1
        return m

    @cython.annotation_typing(False)
    def _write(self, u_P: float, u_N: float, now: float) -> None:
        # eq. (1) has one input u = u_P = -u_N; a mismatched pair is averaged
        self._u = 0.5 * (u_P - u_N)
        self.commands += 1

    @cython.annotation_typing(False)
    def _write_load(self, force: float, now: float) -> None:
        # held over the coming period like u; a world whose load is not commanded ignores it
        self._f_load = force
        self._world.command_load(force)

    def _safe_state(self) -> None:
        # the load stops pushing in the same call as the valves close (issue 27)
        self._f_load = 0.0
        self._world.command_load(0.0)
        self._u = 0.0

    def _close(self) -> None:
        self._f_load = 0.0
        self._u = 0.0

    def _wait_for_sample(self, timeout: float) -> bool:
        return True  # a sample is always there: the world is sampled on demand

    def _stats(self) -> dict:
        world_stats = self.world.stats() if callable(getattr(self.world, "stats", None)) else {}
        return {"samples": self.samples, "commands": self.commands, **world_stats}

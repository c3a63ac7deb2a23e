"""The arming prediction's nominal run, cycle by cycle (compiled: nominal.pxd).

The nominal run (:func:`epneu_rt.arming._nominal_run`) has no supervisor, recorder, load,
faults or delay, so each of its cycles is the Runtime's ``read -> step -> write ->
after_cycle`` on the same backend and controller and nothing else. :func:`run` makes those
cycles in C (compiled): the controller's ``step`` is its C method, and the three figures the
prediction keeps (true position, reference, command) go into arrays as C doubles.

On the plain simulated bench the nominal run always has (the ``sim`` backend over a
:class:`~epneu_rt.sim.world.SimWorld` with no load model, ideal sensors without offsets,
sampling ahead), the backend's and the world's part of each cycle is written out here
(:func:`_run_plain`): the same plant integration (``Plant.advance`` over the same interval
with the same held command) and the same sample (``SensorModel`` ideal: the plant's t, y,
v, pressures, ``acceleration()``, ``force_now()``), without the HAL template's checks and
counters and the Python calls between the layers. The same operations in the same order:
the same numbers bit for bit (tests/test_sweep_speed.py, against
``arming.predict_by_simulate``, which runs the daemon's Runtime through simulate()). Any
other backend takes :func:`_run_calls`, the HAL's own calls one by one.
"""
from __future__ import annotations

import math

import cython

from hal.base import Measurement
from hal.sim import SimBackend

from .sim.plant import Plant
from .sim.sensors import SensorModel
from .sim.world import SimWorld

if cython.compiled:
    from cython.cimports.libc.math import isfinite as _isfinite
else:
    from math import isfinite as _isfinite

_SAME_T = 1e-9    # hal.sim's tolerance: a world within it of the time asked for is there
# the backend's methods a plain cycle stands for (one replaced on the instance: not plain)
_CYCLE_METHODS = ("read", "write", "after_cycle", "_read", "_write", "_write_load", "_after_cycle", "_advance_to")


class Irregular(Exception):
    """A cycle did something the plain cycle does not model (a read that is not a
    Measurement, a non-finite command, a catch-up over a gap): the caller hands the run to
    the Runtime, which handles it as a fault."""


def plain_world(backend):
    """The :class:`SimWorld` behind ``backend`` when :func:`_run_plain` is that backend's
    cycle exactly (the sim backend itself, no method replaced on it, sampling ahead, over a
    SimWorld without a load model or schedule, whose sensors are ideal without offsets or
    load-cell noise and whose plant is a :class:`Plant`); else None."""
    if type(backend) is not SimBackend or not getattr(backend, "_ahead", False):   # set at open()
        return None
    if any(name in vars(backend) for name in _CYCLE_METHODS):
        return None
    world = backend.world
    if type(world) is not SimWorld or world.load is not None or world.schedule is not None:
        return None
    sensors = world.sensors
    if type(sensors) is not SensorModel or not sensors.ideal or sensors.offsets or sensors.load_noise != 0.0:
        return None     # (a noisy load cell: _sample reads the plant's force exactly)
    if not isinstance(world.plant, Plant):
        return None
    return world


def run(backend, ctl, n, period, y_true, y_ref, u_out):
    """``n`` cycles at ``t = k * period`` (k = 0 .. n - 1), each ``read``, the controller's
    ``step``, ``write(u, -u, t, 0.0)``, ``after_cycle`` as the Runtime's cycle makes them, on
    an open backend whose first sample was read at arming. Row k of ``y_true``, ``y_ref``,
    ``u_out`` (float64 arrays of at least n) is cycle k's true position (m), the
    controller's reference (m) and command (V). Returns n. An exception from the backend or
    the controller propagates, and :class:`Irregular` where the plain cycle stops modelling
    the Runtime's (the rows are then incomplete)."""
    world = plain_world(backend)
    if world is None:
        return _run_calls(backend, ctl, n, period, y_true, y_ref, u_out)
    return _run_plain(backend, world.plant, ctl, n, period, y_true, y_ref, u_out)


def _run_calls(backend, ctl, n, period, y_true, y_ref, u_out):
    """:func:`run` through the HAL's template methods, any backend."""
    read, write, after = backend.read, backend.write, backend.after_cycle
    ys, rs, us = y_true, y_ref, u_out       # compiled: typed memoryviews of the arrays
    for k in range(n):
        t = k * period
        got = read(t)
        if not isinstance(got, Measurement):
            raise Irregular(f"read() returned {type(got).__name__}")
        m = got
        u = ctl.step(t, m)
        write(u, -u, t, 0.0)
        ys[k] = m.true_position
        rs[k] = ctl.y_ref
        us[k] = u
        after(t)
    return n


def _sample(plant, seq):
    """``SimWorld.sample(seq)`` with ideal sensors and no load model: ``SensorModel._sample``'s
    ideal reading, then the world's ``load_force`` (the plant's F_ext now)."""
    m = Measurement.__new__(Measurement)
    y = plant.y
    m.t = plant.t
    m.seq = seq
    m.position = y
    m.p_P = plant.p_P
    m.p_N = plant.p_N
    m.velocity = plant.v
    m.acceleration = plant.acceleration()
    m.true_position = y
    m.load_force = plant.force_now()
    return m


def _run_plain(backend, plant, ctl, n, period, y_true, y_ref, u_out):
    """:func:`run` on the plain sim backend (:func:`plain_world`), its cycle written out:

    * read (``SimBackend._read``): the sample taken after the last cycle, or (none yet, or
      the world behind ``t``) the world brought to ``t`` and sampled;
    * write (``BenchBackend.write`` -> ``_write_load(0.0)``, ``_write``): a non-finite
      command is :class:`Irregular` (the template would drive safe and raise); the command
      held is ``0.5 * (u_P - u_N)``;
    * after_cycle (``_advance_to(t + period)``, then the next sample): the plant advanced
      over the gap to ``t + period`` unless already there; a gap over 1.5 periods (the
      backend would split it) is :class:`Irregular`.

    The backend's sequence number, next sample and held command are left as its own cycle
    would leave them; its counters (reads, writes, samples) are not advanced."""
    ys, rs, us = y_true, y_ref, u_out       # compiled: typed memoryviews of the arrays
    max_gap = backend._max_gap
    seq = backend._seq
    nxt = backend._next
    held = backend._u
    for k in range(n):
        t = k * period
        # read
        m = nxt
        nxt = None
        if m is None or t - plant.t > _SAME_T:
            gap = t - plant.t
            if not gap < _SAME_T:
                if gap > max_gap:
                    raise Irregular(f"a gap of {gap:g} s before t = {t:g} s")
                plant.advance(gap, held)
            m = _sample(plant, seq + 1)
        seq = m.seq
        u = ctl.step(t, m)
        # write
        if not _isfinite(u):
            raise Irregular(f"non-finite command {u!r} at t = {t:g} s")
        held = 0.5 * (u - -u)
        ys[k] = m.true_position
        rs[k] = ctl.y_ref
        us[k] = u
        # after_cycle
        gap = (t + period) - plant.t
        if not gap < _SAME_T:
            if gap > max_gap:
                raise Irregular(f"a gap of {gap:g} s after t = {t:g} s")
            plant.advance(gap, held)
        nxt = _sample(plant, seq + 1)
    backend._seq = seq
    backend._next = nxt
    backend._u = held
    backend._f_load = 0.0
    return n

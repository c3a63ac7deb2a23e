"""Transport delay of the bench's link (``sim.delay_cycles``), as a world wrapper.

``command``: N loop periods between a command and the valves acting on it (the valves
see, at time t, the command that was written at t - N T). ``measurement``: the controller
gets the sample taken N periods ago (with a new sequence number: the frame is new, its
content old). Both are kept by time, not by call count, so an overrun that the sim
backend integrates in pieces, or a read at another time (arming), shifts nothing. Across a gap
in the reads (a stall of the loop) the reader gets the current content, not the last sample
read before the gap (see :meth:`DelayedWorld.sample`). Before
the first N periods the valves see 0 V and the reader the first sample (the bench at rest).
"""
from __future__ import annotations

import math

from hal.base import Measurement

from .wrapper import WorldWrapper

_INF = math.inf


class DelayedWorld(WorldWrapper):
    """A world (hal.sim.World) seen through a link with a transport delay: ``command`` and
    ``measurement`` in loop periods (``sim.delay_cycles``), ``period`` in s."""

    def __init__(self, world, period: float, command: int, measurement: int):
        if command < 0 or measurement < 0:
            raise ValueError("sim.delay_cycles must be >= 0")
        WorldWrapper.__init__(self, world)
        self.period = float(period)
        self.d_cmd = int(command) * self.period
        self.d_meas = int(measurement) * self.period
        self.sample_ahead = bool(getattr(world, "sample_ahead", True))
        self._eps = 1e-6 * self.period
        self.reset_link()

    def reset_link(self) -> None:
        # the link's contents as parallel lists (no tuple per cycle): commands by the time
        # they were written, samples by the time they were taken
        self._cmd_t: list[float] = []
        self._cmd_u: list[float] = []
        self._smp_t: list[float] = []
        self._smp_m: list[Measurement] = []
        self._u_seen = 0.0
        self._next_change = _INF

    def reset(self) -> None:
        self.world.reset()
        self.reset_link()

    # --- command side ----------------------------------------------------------------------
    def _seen_at(self, s: float) -> None:
        """Sets ``_u_seen``, the command the valves see at time s, and ``_next_change``, the
        time it changes next (inf: not yet known)."""
        cmd_t = self._cmd_t
        due = s - self.d_cmd + self._eps
        u, nxt = 0.0, _INF
        for k in range(len(cmd_t)):
            tw = cmd_t[k]
            if tw <= due:
                u = self._cmd_u[k]
            else:
                nxt = tw + self.d_cmd
                break
        self._u_seen = u
        self._next_change = nxt

    def advance(self, duration: float, u: float) -> None:
        world = self.inner
        if self.d_cmd == 0.0:
            world.advance(duration, u)
            return
        t0 = world.now()
        cmd_t, cmd_u = self._cmd_t, self._cmd_u
        if cmd_t and abs(cmd_t[-1] - t0) <= self._eps:
            cmd_t[-1] = t0          # written again at the same time: the later one counts
            cmd_u[-1] = u
        else:
            cmd_t.append(t0)
            cmd_u.append(u)
        # forget what no valve will see again (keep the last one at or before t0 - delay)
        due = t0 - self.d_cmd + self._eps
        k = 0
        while k + 1 < len(cmd_t) and cmd_t[k + 1] <= due:
            k += 1
        if k == 1:          # the usual case: one period gone
            cmd_t.pop(0)
            cmd_u.pop(0)
        elif k:
            del cmd_t[:k]
            del cmd_u[:k]
        end = t0 + duration
        now = t0            # the world's time, read again only after it moved
        while True:
            self._seen_at(now)
            uv, nxt = self._u_seen, self._next_change
            if nxt >= end - self._eps:
                # the rest in one piece (the whole period, as given, when nothing changes in it)
                world.advance(duration if now == t0 else end - now, uv)
                return
            world.advance(nxt - now, uv)
            now = world.now()

    # --- measurement side --------------------------------------------------------------------
    def sample(self, seq):
        world = self.inner
        m = world.sample(seq)
        if self.d_meas == 0.0:
            return m
        now = world.now()
        smp_t, smp_m = self._smp_t, self._smp_m
        smp_t.append(now)
        smp_m.append(m)
        due = now - self.d_meas + self._eps
        k = 0
        while k + 1 < len(smp_t) and smp_t[k + 1] <= due:
            k += 1
        if k == 1:
            smp_t.pop(0)
            smp_m.pop(0)
        elif k:
            del smp_t[:k]
            del smp_m[:k]
        t_old = smp_t[0]
        old = smp_m[0]
        if old is m:
            return m
        if t_old < due - self.period - self._eps:
            # a gap (the loop stalled): the sensors kept sampling and the link kept delivering
            # while nobody read, so the newest frame held is ~d_meas old, not the last one read
            # before the gap. The world was not sampled meanwhile: the freshest content stands
            # in for it (d_meas younger than the true frame, against a whole gap older).
            del smp_t[:-1]
            del smp_m[:-1]
            return m
        # the old content, a new frame: new seq; the true position stays the current one
        return Measurement(old.t, m.seq, old.position, old.p_P, old.p_N, old.velocity, old.acceleration,
                           m.true_position, old.load_force)

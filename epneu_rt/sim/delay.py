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

from hal.base import Measurement

from .wrapper import WorldWrapper


class DelayedWorld(WorldWrapper):
    """A world (hal.sim.World) seen through a link with a transport delay."""

    def __init__(self, world, period: float, command: int = 0, measurement: int = 0):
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
        self._cmds: list[tuple[float, float]] = []     # (time written, command)
        self._samples: list[tuple[float, Measurement]] = []

    def reset(self) -> None:
        self.world.reset()
        self.reset_link()

    # --- command side ----------------------------------------------------------------------
    def _seen_at(self, s: float) -> tuple[float, float]:
        """(command the valves see at time s, time it changes next (inf: not yet known))."""
        cmds = self._cmds
        due = s - self.d_cmd + self._eps
        u, nxt = 0.0, float("inf")
        for tw, uc in cmds:
            if tw <= due:
                u = uc
            else:
                nxt = tw + self.d_cmd
                break
        return u, nxt

    def advance(self, duration: float, u: float) -> None:
        if self.d_cmd == 0.0:
            self.world.advance(duration, u)
            return
        world = self.world
        t0 = world.t
        cmds = self._cmds
        if cmds and abs(cmds[-1][0] - t0) <= self._eps:
            cmds[-1] = (t0, u)      # written again at the same time: the later one counts
        else:
            cmds.append((t0, u))
        # forget what no valve will see again (keep the last one at or before t0 - delay)
        due = t0 - self.d_cmd + self._eps
        k = 0
        while k + 1 < len(cmds) and cmds[k + 1][0] <= due:
            k += 1
        if k:
            del cmds[:k]
        end = t0 + duration
        now = t0            # the world's time, read again only after it moved
        while True:
            uv, nxt = self._seen_at(now)
            if nxt >= end - self._eps:
                # the rest in one piece (the whole period, as given, when nothing changes in it)
                world.advance(duration if now == t0 else end - now, uv)
                return
            world.advance(nxt - now, uv)
            now = world.t

    # --- measurement side --------------------------------------------------------------------
    def sample(self, seq):
        m = self.world.sample(seq)
        if self.d_meas == 0.0:
            return m
        now = self.world.t
        samples = self._samples
        samples.append((now, m))
        due = now - self.d_meas + self._eps
        k = 0
        while k + 1 < len(samples) and samples[k + 1][0] <= due:
            k += 1
        if k:
            del samples[:k]
        t_old, old = samples[0]
        if old is m:
            return m
        if t_old < due - self.period - self._eps:
            # a gap (the loop stalled): the sensors kept sampling and the link kept delivering
            # while nobody read, so the newest frame held is ~d_meas old, not the last one read
            # before the gap. The world was not sampled meanwhile: the freshest content stands
            # in for it (d_meas younger than the true frame, against a whole gap older).
            del samples[:-1]
            return m
        # the old content, a new frame: new seq; the true position stays the current one
        return Measurement(old.t, m.seq, old.position, old.p_P, old.p_N, old.velocity, old.acceleration,
                           m.true_position)

"""The base of the world wrappers (fault injection, the link's delay): a world seen through
something, with the inner world's time, plant, initial state and counters passed through.
``inner`` is the same world as ``world``, as C calls see it (hal.sim.WorldBase)."""
from __future__ import annotations

from hal.sim import WorldBase, as_world_base


class WorldWrapper(WorldBase):
    def __init__(self, world):
        self.world = world
        self.inner = as_world_base(world)

    def now(self) -> float:
        return self.inner.now()

    def command_load(self, force):
        # the load node is not behind the valves' link: its reference passes straight through
        self.inner.command_load(force)

    @property
    def t(self) -> float:
        return self.world.t

    @property
    def plant(self):
        return self.world.plant

    @property
    def initial(self):
        return self.world.initial

    @initial.setter
    def initial(self, value):   # simulate(initial=...) reaches the innermost world
        self.world.initial = value

    def stats(self) -> dict:
        return self.world.stats()

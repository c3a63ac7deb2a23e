# Types for the compiled build of hal/sim.py (setup.py; the code is the .py's): the backend's
# cycle state as C fields, the world called through WorldBase's C methods.
import cython
from hal.base cimport BenchBackend, Measurement


cdef class WorldBase:
    cpdef double now(self) except? -1.0
    cpdef advance(self, double duration, double u)
    cpdef sample(self, seq)
    cpdef command_load(self, force)


cdef class ProtocolWorld(WorldBase):
    cdef public object world

    cpdef double now(self) except? -1.0
    cpdef advance(self, double duration, double u)
    cpdef sample(self, seq)
    cpdef command_load(self, force)


cdef class SimBackend(BenchBackend):
    cdef dict __dict__
    cdef public object world, _next
    cdef public WorldBase _world
    cdef public double _period, _max_gap, _u, _f_load
    cdef public long long samples, commands, _seq
    cdef public bint _ahead

    @cython.locals(world=WorldBase, gap=double, n="long long", end=double, piece=double)
    cpdef _advance_to(self, double target)
    cpdef _read(self, now)
    cpdef _write(self, u_P, u_N, now)
    cpdef _write_load(self, force, now)
    cpdef _after_cycle(self, now)

# Types for the compiled build of wrapper.py (setup.py; the code is the .py's). A C base, so
# that DelayedWorld (compiled) can derive from it; FaultyWorld (pure Python) still does.
from hal.sim cimport WorldBase


cdef class WorldWrapper(WorldBase):
    cdef public object world
    cdef public WorldBase inner

    cpdef double now(self) except? -1.0
    cpdef command_load(self, force)

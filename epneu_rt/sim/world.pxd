# Types for the compiled build of world.py (setup.py; the code is the .py's).
from hal.sim cimport WorldBase
from epneu_rt.sim.plant cimport Plant
from epneu_rt.sim.sensors cimport SensorModel


cdef class SimWorld(WorldBase):
    cdef public Plant plant
    cdef public object initial, sensors_section, load, schedule
    cdef public SensorModel sensors
    cdef public double load_ref

    cpdef double now(self) except? -1.0
    cpdef advance(self, double duration, double u)
    cpdef sample(self, seq)
    cpdef command_load(self, force)

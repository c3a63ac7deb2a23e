# Types for the compiled build of world.py (setup.py; the code is the .py's).
from epneu_rt.sim.plant cimport Plant
from epneu_rt.sim.sensors cimport SensorModel


cdef class SimWorld:
    cdef public Plant plant
    cdef public object initial, sensors_section, advance
    cdef public SensorModel sensors

    cpdef sample(self, seq)

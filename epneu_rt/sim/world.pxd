# Types for the compiled build of world.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from hal.sim cimport WorldBase
from epneu_rt.sim.load cimport LoadModel
from epneu_rt.sim.plant cimport Disturbance, Plant
from epneu_rt.sim.sensors cimport SensorModel


cdef double _NAN


cdef class SimWorld(WorldBase):
    cdef public Plant plant
    cdef public object initial, sensors_section
    cdef public LoadModel load
    cdef public Disturbance schedule
    cdef public SensorModel sensors
    cdef public double load_ref

    cpdef double now(self) except? -1.0
    cpdef double load_reference(self) except? -1.0
    @cython.locals(load=LoadModel, plant=Plant, t0=double, f0=double, f1=double)
    cpdef advance(self, double duration, double u)
    @cython.locals(m=Measurement, load=LoadModel)
    cpdef sample(self, seq)
    cpdef command_load(self, force)

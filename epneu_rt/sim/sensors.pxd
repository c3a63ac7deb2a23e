# Types for the compiled build of sensors.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from epneu_rt.sim.plant cimport Plant


@cython.locals(q=double)
cdef double _quantised(double y, double res) except? -1.0


cdef class SensorModel:
    cdef public bint ideal
    cdef public double res, noise
    cdef public object rng, _random
    cdef public double y_off, p_off
    cdef public bint offsets
    cdef public double load_noise
    cdef public object load_rng

    @cython.locals(s=double)
    cpdef double load_reading(self, double force) except? -1.0

    cpdef Measurement sample(self, Plant plant, seq)
    @cython.locals(y=double, res=double)
    cpdef Measurement _offset(self, Measurement m)
    @cython.locals(y=double, yq=double, res=double, s=double, x2pi=double, g2rad=double, pP=double, pN=double)
    cpdef Measurement _sample(self, Plant plant, seq)

# Types for the compiled build of load.py (setup.py; the code is the .py's): the models' state
# as C doubles, so the world's call per period and the PID's substeps are C arithmetic.
import cython


cdef class LoadModel:
    cdef public double force

    cpdef reset(self, double force=*)
    cpdef double step(self, double duration, double reference, double velocity) except? -1.0


cdef class IdealLoad(LoadModel):
    cpdef reset(self, double force=*)
    cpdef double step(self, double duration, double reference, double velocity) except? -1.0


cdef class PidCylinderLoad(LoadModel):
    cdef public double kp, ki, kd, gain, stiffness, limit, wv, c, integral, e_last
    cdef public int substeps

    cpdef reset(self, double force=*)
    @cython.locals(n=int, _=int, h=double, F=double, c=double, integral=double, lim=double, e=double, de=double,
                   cmd=double, a=double)
    cpdef double step(self, double duration, double reference, double velocity) except? -1.0

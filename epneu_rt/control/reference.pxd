# Types for the compiled build of reference.py (setup.py; the code is the .py's).
import cython


cdef class Sine:
    cdef public double a, w, offset, phase

    @cython.locals(a=double, w=double, s=double, c=double)
    cpdef tuple at(self, double t)


cdef class Constant:
    cdef public double value

    cpdef tuple at(self, double t)


cdef class SmoothStep:
    cdef public double y0, y1, t0, T

    @cython.locals(tau=double, h=double, T=double, t2=double, t3=double, t4=double, s=double, ds=double,
                   dds=double, ddds=double)
    cpdef tuple at(self, double t)

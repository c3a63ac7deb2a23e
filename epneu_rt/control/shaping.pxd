# Types for the compiled build of shaping.py (setup.py; the code is the .py's).
import cython


cdef class NotchFilter:
    cdef public double b0, b1, b2, a1, a2, s1, s2

    cpdef reset(self)
    @cython.locals(y=double)
    cpdef double step(self, double x) except? -1.0

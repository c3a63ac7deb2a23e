# Types for the compiled build of kalman.py (setup.py; the code is the .py's): the state and
# the steady-state gains as C doubles, so a step is plain floating-point arithmetic.
import cython
from hal.base cimport Measurement


cdef class KalmanEstimator:
    cdef public double M, bv, S, period, q_f, q_p, r_y, r_p, force, pneumatic_force, force_rate, _dt_used
    cdef public dict _cache
    cdef public object P_prior
    cdef public double _x0, _x1, _x2, _x3, _x4, _x5
    cdef public double _a00, _a01, _a02, _a03, _a04, _a05, _a10, _a11, _a12, _a13, _a14, _a15, _a23, _a45
    cdef public double _k00, _k01, _k10, _k11, _k20, _k21, _k30, _k31, _k40, _k41, _k50, _k51

    cpdef tuple step(self, Measurement m, double dt)
    @cython.locals(e0=double, e1=double, y=double, v=double, P=double, dP=double, F=double, dF=double, Ft=double)
    cpdef tuple step_known(self, Measurement m, double dt, double force_known)
    cpdef take_known(self, double force_known)

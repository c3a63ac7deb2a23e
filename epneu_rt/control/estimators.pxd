# Types for the compiled build of estimators.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement


cdef class ExactStates:
    pass


cdef class LevantDifferentiator:
    cdef public double L, _l0, _l1, _l2, z0, z1, z2

    @cython.locals(z0=double, z1=double, z2=double, e=double, ae=double, s=double)
    cpdef tuple step(self, Measurement m, double dt)


cdef class SuperTwistingObserver:
    cdef public double GB, k1, k2, s_hat, nu1, z
    cdef public tuple G, GA, _x_prev
    cdef public bint implicit
    cdef public list problems

    @cython.locals(x0=double, x1=double, x2=double, g0=double, g1=double, g2=double, ga1=double, ga2=double,
                   xp1=double, xp2=double, s=double, gax=double, k1=double, k2=double, nu1=double, xi=double,
                   lim=double, axi=double, e=double, sgn=double, root=double, a=double, z=double)
    cpdef double step(self, tuple x, double ubar_applied, double dt)

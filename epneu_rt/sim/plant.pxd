# Types for the compiled build of plant.py (setup.py; the code is the .py's).
import cython


cdef class Disturbance:
    cdef public list sines, steps
    cdef public double const
    cdef int _shape
    cdef double _a, _w, _ph

    cpdef double force(self, double t)
    cpdef double rate(self, double t)


cdef class Plant:
    cdef public object model
    cdef public Disturbance disturbance
    cdef public int substeps
    cdef public double stroke, p_supply, p_exhaust
    cdef public tuple _c, _psi_pos, _psi_neg
    cdef public double _F_t, _F_val
    cdef public double t, y, v, p_P, p_N
    cdef public bint at_stop

    @cython.locals(n=int, h=double, hh=double, h6=double, V0=double, S=double, krT=double, SrT=double,
                   bv=double, M=double, a0=double, a1=double, a2=double, a3=double, a4=double, a5=double,
                   b0=double, b1=double, b2=double, b3=double, b4=double, b5=double,
                   c0=double, c1=double, c2=double, c3=double, c4=double, c5=double,
                   y=double, v=double, pP=double, pN=double, t=double, stroke=double, p_lo=double, p_hi=double,
                   Fa=double, Fm=double, Fb=double, V_P=double, V_N=double, dist=Disturbance,
                   k1y=double, k1P=double, k1N=double, k1v=double,
                   y2=double, v2=double, P2=double, N2=double, k2y=double, k2P=double, k2N=double, k2v=double,
                   y3=double, v3=double, P3=double, N3=double, k3y=double, k3P=double, k3N=double, k3v=double,
                   y4=double, v4=double, P4=double, N4=double, k4P=double, k4N=double, k4v=double)
    cpdef advance(self, double duration, double u)

    cpdef double force_now(self)

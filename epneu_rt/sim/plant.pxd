# Types for the compiled build of plant.py (setup.py; the code is the .py's).
import cython


cdef class Disturbance:
    cdef public list sines, steps
    cdef public double const
    cdef int _shape
    cdef double _a, _w, _ph, _r0, _rk, _rt0

    cpdef set_ramp(self, double t0, double duration, double f0, double f1)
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


cdef class TwinPlant(Plant):
    cdef public double Fc, Fs, dFs, vs, wn, wn2, zw2, dead, u_off, kflow
    cdef public bint friction_on, equilibrium_start, stuck
    cdef public double direction, x_s, x_sd, c_last, _sgn, t_break, t_stop
    cdef public long events
    cdef public double V0, S, krT, SrT, bv, M
    cdef public double a0, a1, a2, a3, a4, a5, b0, b1, b2, b3, b4, b5, c0, c1, c2, c3, c4, c5
    cdef public double _dy, _dv, _dP, _dN, _dxs, _dxsd
    cdef public double _ey, _ev, _eP, _eN, _ex, _exd, _eF

    @cython.locals(D=double, s=double, blocked=bint)
    cpdef _stick_or_slip(self, double F)
    cpdef double drive_force(self, double F)
    @cython.locals(r=double)
    cpdef double friction_force(self, double v)
    cpdef double force_now(self)
    @cython.locals(x=double, ue=double, dz=double, psP=double, psN=double, V0=double, S=double, SrT=double,
                   Ff=double, r=double)
    cdef void _deriv(self, double y, double v, double P, double N, double xs, double xsd, double F, double c)
    @cython.locals(dist=Disturbance, t=double, hh=double, h6=double, F0=double, Fm=double, F1=double,
                   y=double, v=double, P=double, N=double, xs=double, xsd=double,
                   k1y=double, k1v=double, k1P=double, k1N=double, k1x=double, k1xd=double,
                   k2y=double, k2v=double, k2P=double, k2N=double, k2x=double, k2xd=double,
                   k3y=double, k3v=double, k3P=double, k3N=double, k3x=double, k3xd=double)
    cdef void _rk4(self, double tau, double c)
    cdef double _event(self, double tau, double c, int kind)
    @cython.locals(a=double, fa=double, b=double, fb=double, x=double, x_prev=double, fx=double)
    cdef double _locate(self, double tau, double c, int kind, double f0, double f1)
    @cython.locals(p_lo=double, p_hi=double)
    cdef void _commit(self, double tau)
    @cython.locals(rem=double, events=int, theta=double, D1=double, s=double, blocked=bint, g0=double,
                   d=double, f0=double)
    cdef void _substep(self, double h, double c)
    @cython.locals(n=int, h=double, c=double)
    cpdef advance(self, double duration, double u)

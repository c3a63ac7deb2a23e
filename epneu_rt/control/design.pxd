# Types for the compiled build of design.py (setup.py; the code is the .py's).
import cython


cdef class NominalTrajectory:
    cdef public object M, x0, delta0, _E
    cdef public double tf, period
    cdef public tuple _Ef
    cdef public list _m3, state
    cdef public long k, _n_tf

    @cython.locals(s0=double, s1=double, s2=double, s3=double, s4=double, s5=double,
                   e00=double, e01=double, e02=double, e03=double, e04=double, e05=double,
                   e10=double, e11=double, e12=double, e13=double, e14=double, e15=double,
                   e20=double, e21=double, e22=double, e23=double, e24=double, e25=double,
                   e30=double, e31=double, e32=double, e33=double, e34=double, e35=double,
                   e40=double, e41=double, e42=double, e43=double, e44=double, e45=double,
                   e50=double, e51=double, e52=double, e53=double, e54=double, e55=double)
    cpdef advance(self)

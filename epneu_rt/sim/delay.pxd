# Types for the compiled build of delay.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from hal.sim cimport WorldBase
from epneu_rt.sim.wrapper cimport WorldWrapper


cdef double _INF


cdef class DelayedWorld(WorldWrapper):
    cdef public double period, d_cmd, d_meas, _eps, _u_seen, _next_change
    cdef public bint sample_ahead
    cdef public list _cmd_t, _cmd_u, _smp_t, _smp_m

    @cython.locals(due=double, u=double, nxt=double, tw=double, k=Py_ssize_t, cmd_t=list)
    cpdef _seen_at(self, double s)

    @cython.locals(world=WorldBase, t0=double, now=double, due=double, end=double, k=Py_ssize_t, cmd_t=list,
                   cmd_u=list, uv=double, nxt=double)
    cpdef advance(self, double duration, double u)

    @cython.locals(world=WorldBase, now=double, due=double, t_old=double, k=Py_ssize_t, smp_t=list, smp_m=list,
                   m=Measurement, old=Measurement)
    cpdef sample(self, seq)

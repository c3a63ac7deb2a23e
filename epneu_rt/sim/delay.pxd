# Types for the compiled build of delay.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from epneu_rt.sim.wrapper cimport WorldWrapper


cdef class DelayedWorld(WorldWrapper):
    cdef public double period, d_cmd, d_meas, _eps
    cdef public bint sample_ahead
    cdef public list _cmds, _samples

    @cython.locals(due=double, u=double, nxt=double, tw=double, uc=double)
    cpdef tuple _seen_at(self, double s)

    @cython.locals(t0=double, now=double, due=double, end=double, k=Py_ssize_t, cmds=list, uv=double,
                   nxt=double)
    cpdef advance(self, double duration, double u)

    @cython.locals(now=double, due=double, t_old=double, k=Py_ssize_t, samples=list, m=Measurement, old=Measurement)
    cpdef sample(self, seq)

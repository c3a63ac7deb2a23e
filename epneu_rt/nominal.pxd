# Types for the compiled build of nominal.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from hal.sim cimport SimBackend
from epneu_rt.control.controller cimport _Base
from epneu_rt.sim.plant cimport Plant


cdef double _SAME_T

cpdef long run(object backend, _Base ctl, long n, double period, y_true, y_ref, u_out) except -1

@cython.locals(k=long, t=double, u=double, m=Measurement, ys="double[:]", rs="double[:]", us="double[:]")
cpdef long _run_calls(object backend, _Base ctl, long n, double period, y_true, y_ref, u_out) except -1

@cython.locals(m=Measurement, y=double)
cdef Measurement _sample(Plant plant, long long seq)

@cython.locals(k=long, t=double, u=double, gap=double, max_gap=double, held=double, seq="long long",
               m=Measurement, nxt=Measurement, ys="double[:]", rs="double[:]", us="double[:]")
cpdef long _run_plain(SimBackend backend, Plant plant, _Base ctl, long n, double period, y_true, y_ref, u_out) except -1

# Types for the compiled build of supervisor.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from epneu_rt.control.controller cimport _Base


cdef class Supervisor:
    cdef public bint enabled
    cdef public double y_lim, v_max, p_min, p_max, max_obs, jump_slack
    cdef public long stale_cycles, max_sat_cycles
    cdef public object fault
    cdef public list faults
    cdef public long _same_seq, _same_val, _sat, _growing
    cdef public long long _seq
    cdef public bint _have_seq, _have_last
    cdef public double _last_t, _last_y, _last_pP, _last_pN
    cdef public double _win_end, _win_peak, _prev_peak, _window_s, _growth, _min_peak, _envelope_min

    @cython.locals(y=double, pP=double, pN=double, dt=double, have_last=bint, last_t=double, last_y=double,
                   last_pP=double, last_pN=double)
    cpdef check_measurement(self, double t, Measurement m)

    @cython.locals(v=double)
    cpdef check_control(self, double t, _Base ctl, double u)

    @cython.locals(e=double, room=double, envelope=double, peak=double, prev=double)
    cpdef _check_divergence(self, double t, _Base ctl)

# Types for the compiled build of loop.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from epneu_rt.control.controller cimport _Base
from epneu_rt.record.producer cimport CycleSink
from epneu_rt.runtime.clocks cimport SimClock
from epneu_rt.runtime.metrics cimport OnlineStats
# the module, not the name: loop.py also imports Histogram as a Python name (tests, callers)
from epneu_rt.runtime cimport metrics as _metrics_c
from epneu_rt.runtime.supervisor cimport Supervisor


cdef long _FLAG_OVERRUN, _FLAG_STALE, _FLAG_FAULTED, _FLAG_SATURATED, _FLAG_AFTER_TF


cdef class Runtime:
    cdef public _Base ctl
    cdef public object cfg, hal, rec, notifier, mode, trigger, stop_reason, design, rt, m0
    cdef public object _last_seq, _last_fault, progress, record_failure, _last_m, _watchdog
    cdef public object seg, _next, transitions, _switch_lock
    cdef public bint _seg_end, _next_clears
    cdef public long long k0, k_end, k_last, cycles_before, n_transitions, _overruns_base
    cdef public double hal_t0, _seg_perf0
    cdef public long long progress_every, rec_check_every, stop_rows
    cdef public double period, duration, busy_wait, safe_v, loop_wall_s, trigger_timeout, _armed_at, start_delay_s, sync_timeout, _last_t
    cdef public SimClock clock
    cdef public CycleSink sink
    cdef public bint overrun_fault, exit_on_fault, _stop, record_on_error_safe, load_on
    cdef public object load_ref
    cdef public long overrun_streak_limit
    cdef public Supervisor sup
    cdef public _metrics_c.Histogram compute, wakeup
    cdef public OnlineStats stats
    cdef public long long cycles, overruns, max_overrun_streak, repeated_faults

    @cython.locals(safe=double, u=double, u_P=double, u_N=double, f_ref=double, f_cmd=double, f_ext=double, compute_us=double, y=double, y_true=double,
                   pP=double, pN=double, sup=Supervisor, ctl=_Base, m=Measurement, th=double)
    cpdef _cycle(self, double t, long long k, double t0, double wake_us, long flags=*)

    @cython.locals(k="long long", t=double, t0=double, period=double, flags=long, sup=Supervisor,
                   check_every="long long", check_in="long long")
    cpdef _loop(self, SimClock clock)

# Types for the compiled build of clocks.py (setup.py; the code is the .py's).
import cython


cdef class SimClock:
    cdef public long long n_max, k, missed, streak, overruns, max_streak
    cdef public double late_s
    cdef public bint fresh
    cdef public object error
    cdef public list stalls, _pending

    @cython.locals(k="long long", missed="long long")
    cpdef long long next(self)
    cpdef long long _after(self, long long k, long long missed)


cdef class TimerClock(SimClock):
    cdef public double period, busy_wait, t_start
    cdef public bint release_gil

    @cython.locals(k="long long", n_max="long long", period=double, deadline=double,
                   wake_at=double, now=double, late=double)
    cpdef long long next(self)


cdef class TriggerClock(SimClock):
    cdef public object backend
    cdef public double period, timeout
    cdef public long long skip

    @cython.locals(k="long long")
    cpdef long long next(self)

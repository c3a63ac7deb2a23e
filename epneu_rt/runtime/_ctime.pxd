# clock_nanosleep with TIMER_ABSTIME, for the compiled TimerClock (clocks.py). Cython's
# posix/time.pxd declares the constants and struct but not this function.
from posix.time cimport timespec, CLOCK_MONOTONIC, TIMER_ABSTIME
from posix.types cimport clockid_t

cdef extern from "<time.h>" nogil:
    int clock_nanosleep(clockid_t clock_id, int flags, const timespec *request, timespec *remain)


cdef inline void sleep_until_monotonic(double t) noexcept nogil:
    """Sleep until CLOCK_MONOTONIC reads ``t`` (s; time.monotonic()'s clock). EINTR (a
    signal) ends the sleep early: the caller's busy-wait tail and deadline check handle it.
    Callable without the GIL (a serving daemon's clock releases it: ``TimerClock.release_gil``)."""
    cdef timespec ts
    cdef long long ns = <long long>(t * 1e9)
    ts.tv_sec = ns // 1000000000
    ts.tv_nsec = ns % 1000000000
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL)

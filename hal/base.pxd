# Types for the compiled build of hal/base.py (setup.py): Measurement as a C struct; the
# template's state of BenchBackend as C fields (no attribute dictionary on the 1 kHz path).
cdef class Measurement:
    cdef public double t, position, p_P, p_N, velocity, acceleration, true_position, load_force
    cdef public long long seq


cdef class BenchBackend:
    cdef public bint _hal_open
    cdef public long long _hal_opens, _hal_reads, _hal_writes, _hal_safe_states, _hal_closes
    cdef public long long _hal_after_cycles, _hal_waits, _hal_errors, _hal_backend_errors
    cdef public long long _hal_non_finite_commands, _hal_safe_state_failures

    # the hooks of the cycle, called by the template as C calls (a Python subclass's own
    # methods still override them)
    cpdef _read(self, now)
    cpdef _write(self, u_P, u_N, now)
    cpdef _write_load(self, force, now)
    cpdef _after_cycle(self, now)

# Types for the compiled build of hal/base.py (setup.py): Measurement as a C struct.
cdef class Measurement:
    cdef public double t, position, p_P, p_N, velocity, acceleration, true_position
    cdef public long long seq

# Types for the compiled build of producer.py (setup.py; the code is the .py's): put() as a C
# call with C arguments, the ring's slots as a typed view (C stores).
import cython


cdef class CycleSink:
    cpdef put(self, double t, long long seq, double y, double y_true, double y_ref, double sigma,
              double sigma_dot, double sigma_ddot, double v_hat, double p_P, double p_N, double u, double u_P,
              double u_N, double u_n, double u_d, double delta_hat, double sigma_star, long long flags,
              double compute_us, double wakeup_us, double f_ext_ref, double f_ext)


cdef class TupleSink(CycleSink):
    cdef public object target

    cpdef put(self, double t, long long seq, double y, double y_true, double y_ref, double sigma,
              double sigma_dot, double sigma_ddot, double v_hat, double p_P, double p_N, double u, double u_P,
              double u_N, double u_n, double u_d, double delta_hat, double sigma_star, long long flags,
              double compute_us, double wakeup_us, double f_ext_ref, double f_ext)


cdef class RingProducer(CycleSink):
    cdef public object mm, on_full
    cdef object _pack_row, _pack_u64, _unpack_u64, _pack_i64, _time_ns
    cdef double[::1] slots
    cdef public long long q, head, tail, dropped, lost
    cdef public bint failed

    @cython.locals(head="long long", q="long long", i="Py_ssize_t", s="double[::1]")
    cpdef put(self, double t, long long seq, double y, double y_true, double y_ref, double sigma,
              double sigma_dot, double sigma_ddot, double v_hat, double p_P, double p_N, double u, double u_P,
              double u_N, double u_n, double u_d, double delta_hat, double sigma_star, long long flags,
              double compute_us, double wakeup_us, double f_ext_ref, double f_ext)

# Types for the compiled build of metrics.py (setup.py; the code is the .py's).
import cython


cdef class OnlineStats:
    cdef public double tf, t_after, u_max, sup_after, sq_after, sup_all, u_abs_max, tv
    cdef public long k_tf, k_half, n, n_after, n_sat, n_load
    cdef public double load_sq, load_sup, load_ref_sup
    cdef public object sigma_at_tf, sigma_at_half_tf, _u_prev

    @cython.locals(a=double, au=double)
    cpdef add(self, long k, double t, double sigma, double u)
    @cython.locals(e=double)
    cpdef add_load(self, double f_ref, double f)


cdef class Histogram:
    cdef public list bins
    cdef public long long n
    cdef public double max, total

    @cython.locals(i=long)
    cpdef add(self, double us)

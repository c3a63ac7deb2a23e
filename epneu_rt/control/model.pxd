# Types for the compiled build of model.py (setup.py; the code is the .py's).
import cython


cdef class BenchModel:
    cdef public object params, phi, psi_plus, psi_minus
    cdef public double M, bv, S, V0, k, krT, S_over_rT, kS, _SkrT_M, _S2k_M, _bv_M, _bv_M2
    cdef public tuple _pa, _pb, _pc

    @cython.locals(S=double, V0=double, c=double, S2k_M=double, bv_M2=double, bv=double, bv_M=double,
                   a0=double, a1=double, a2=double, a3=double, a4=double, a5=double,
                   b0=double, b1=double, b2=double, b3=double, b4=double, b5=double,
                   c0=double, c1=double, c2=double, c3=double, c4=double, c5=double,
                   V_P=double, V_N=double, inv_P=double, inv_N=double, psi=double,
                   pp=double, mp=double, pn=double, mn=double)
    cpdef tuple psi_phi(self, double y, double v, double p_P, double p_N, double jerk_ref, accel=*)


@cython.locals(need=double, u=double)
cpdef double solve_input(double psi, double phi_pos, double phi_neg, double ubar)


cpdef double dead_zone(double x, double d)
cpdef double dead_zone_inverse(double u, double d)
@cython.locals(th=double, peak=double, r=double, ex=double, g=double, dg=double)
cpdef tuple friction_force(double v, double coulomb, double static, double stribeck_velocity, double smoothing)

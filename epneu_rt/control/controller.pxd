# Types for the compiled build of controller.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from epneu_rt.control.design cimport NominalTrajectory
from epneu_rt.control.estimators cimport SuperTwistingObserver
from epneu_rt.control.model cimport BenchModel, solve_input, dead_zone, dead_zone_inverse, friction_force


cdef class _Base:
    cdef public double period, _dt_max, tf, u_max, t0
    cdef public BenchModel model
    cdef public object reference, estimator, M, K, t_prev, x0
    cdef public bint use_accel, saturated, after_tf, gap
    cdef public list _m
    cdef public NominalTrajectory traj
    cdef public double sigma, sigma_dot, sigma_ddot, y_ref, y_hat, v_hat, u_n, u_d, delta_hat, sigma_star
    cdef public double xs1, xs2, xs3, us, b_delta
    cdef public double psi, phi_pos, phi_neg, u_unsat, u, _ubar_applied
    cdef public long gaps
    cdef public double valve_offset, valve_dead_zone, f_coulomb, f_static, f_stribeck, f_smoothing
    cdef public double _inv_M, friction_hat, _f_prev, opening
    cdef public long f_mode
    cdef public bint _comp_valve, _comp_friction, gap_hold_force

    @cython.locals(t_prev=object, dt=double, gap=bint)
    cpdef double _cycle_dt(self, double t, Measurement m) except? -1.0
    @cython.locals(traj=NominalTrajectory, k=long, after_tf=bint, st=list, m3=list,
                   xs1=double, xs2=double, xs3=double)
    cpdef _desired(self, double tr)
    @cython.locals(tr=double, dt=double, y_r=double, yd_r=double, ydd_r=double, yddd_r=double,
                   y=double, v=double, a=double, x1=double, x2=double, x3=double,
                   xs1=double, xs2=double, xs3=double, us=double, u_n=double,
                   u_d=double, ubar=double, psi=double, phi_p=double, phi_n=double, u=double, lim=double,
                   after_tf=bint, gap=bint, mm=list)
    cpdef double step(self, double t, Measurement m) except? -1.0
    cpdef applied(self, double u)
    @cython.locals(mode=long, vf=double, F=double, _dF=double, prev=double)
    cpdef double _friction_jerk(self, double dt, bint gap, double xs2, double yd_r, double v) except? -1.0
    cpdef double _robust_term(self, double x1, double x2, double x3, double dt) except? -1.0
    cpdef _on_gap(self, double x1, double x2, double x3)


cdef class ISMC(_Base):
    cdef public SuperTwistingObserver observer

    cpdef double _robust_term(self, double x1, double x2, double x3, double dt) except? -1.0
    cpdef _on_gap(self, double x1, double x2, double x3)


cdef class ISMSign(_Base):
    cdef public double gain, _x3_0, _int_un, _un_prev, s

    @cython.locals(s=double)
    cpdef double _robust_term(self, double x1, double x2, double x3, double dt) except? -1.0
    cpdef _on_gap(self, double x1, double x2, double x3)

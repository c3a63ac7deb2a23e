# Types for the compiled build of cascade.py (setup.py; the code is the .py's).
import cython
from hal.base cimport Measurement
from epneu_rt.control.controller cimport _Base
from epneu_rt.control.model cimport BenchModel, friction_force, solve_input
from epneu_rt.control.shaping cimport NotchFilter


cdef class ForceCascade(_Base):
    cdef public object cascade
    cdef public bint _kalman, keep_air_spring
    cdef public double k_f, k_p, k_d, k_i, integral_limit, pressure_ceiling, mass, bv, air_stiffness0
    cdef public double P_d, P_hat, F_hat, P_pred, force_integral, _err_applied, stick_velocity, F_held, F_off, _vd_prev, F_load_slide
    cdef public bint stuck, flip_from_slide
    cdef public long predict_cycles, _hist_i, hold_cycles, _hold_left
    cdef public list _rate_hist
    cdef public double stribeck_drop, breakaway_detect, drop_decay, drop_offset, pulse_step, rest_position
    cdef public long pulse_cycles, _rest, _pulse_left, breakaways
    cdef public bint breakaway_armed, rate_capped
    cdef public double breakaway_rate_limit, breakaway_rate_band, level_up, level_down, t_level_up, t_level_down
    cdef public bint load_measured
    cdef public double load_gain, F_meas_lp
    cdef public bint notch_on
    cdef public long _flip_late
    cdef public double _flip_before
    cdef public NotchFilter notch
    cdef public double slip_brake, slip_brake_velocity, brake_fade, brake_rate_max, brake_offset, brake_rate
    cdef public bint braking

    @cython.locals(tr=double, dt=double, gap=bint, y_r=double, yd_r=double, ydd_r=double, yddd_r=double,
                   y=double, v=double, a=double, F_hat=double, P_hat=double, F_rate=double,
                   xs1=double, xs2=double, xs3=double, us=double,
                   v_d=double, a_d=double, j_d=double, e=double, e_dot=double, M=double,
                   P_d=double, hist=list, P_pred=double, err=double, rate=double, model=BenchModel,
                   psi=double, phi_p=double, phi_n=double, u=double, kSv=double, room_P=double, room_N=double,
                   cap=double, lim=double, pulse_rate=double, v_want=double, F_rest=double)
    cpdef double step(self, double t, Measurement m) except? -1.0
    cpdef applied(self, double u)
    @cython.locals(f=double)
    cpdef tuple _load_known(self, Measurement m, double dt)
    @cython.locals(sv=double, prev=double, moving=bint, reversal=bint)
    cpdef double _friction_flip(self, double P_d, double F_hat, double v, double v_d) except? -1.0
    @cython.locals(rate=double, moved=double)
    cpdef double _breakaway(self, double position, double v_want, double P_hat, double tr) except? -1.0
    @cython.locals(lim=double, band=double, d=double, level=double, floor=double)
    cpdef double _approach(self, double rate, double P_pred, double P_d, double e, double v_want, double tr) except? -1.0
    @cython.locals(slip=double, thr=double, lim=double, rate=double, ahead=bint)
    cpdef _slip_brake(self, double e, double v, double v_d)
    @cython.locals(mode=long, vf=double, F=double, _dF=double, prev=double)
    cpdef double _friction_rate(self, double dt, bint gap, double v_d, double yd_r, double v) except? -1.0
    @cython.locals(err=double, fi=double, lim=double)
    cpdef _integrate(self, double dt)

"""``force_cascade``: a position loop over a pressure-difference (force) loop, built on the
bench's physics instead of cancelling it (issue 24 item 2; docs/control.md, "The force
cascade").

Structure, top to bottom, every cycle::

    desired motion   y_d = y_ref + sigma*(t), v_d, a_d, j_d   (the paper's nominal x*(t), u*(t))
    state estimate   y, v, a, P_hat, F_hat   (Kalman: F_hat = P - M a - b_v v, the force-level
                                       disturbance: load + seal friction + what the model misses)
                     [load_force measured: F_hat = F_meas,lp + F_rest, the load cell's reading
                      through a first-order low-pass at load_force_filter_hz, a known input of
                      the Kalman, whose force state then estimates the rest; docs/control.md
                      "Round 6a"]
    position loop    P_d = M a_d + b_v v_d + F_hat - M (k_p e + k_d e')        e = y - y_d
    friction flip    [stick_velocity > 0: at a reversal of the desired velocity while the
                      piston sticks, F_hat held and P_d stepped by -(F_c + F_s) sign(v before),
                      the calibrated friction, until the piston slides; flip_target
                      last_slide: from the load the last slide saw, by the breakaway F_s]
    breakaway pulse  [breakaway_pulse_s > 0: the measured position moves breakaway_detect from
                      where it rested, the desired velocity within the Stribeck velocity: the
                      calibrated drop F_s - F_c out of P at valve level (a force-rate pulse) and
                      in P_d, handed to F_hat as the piston slides; docs/control.md "Round 4"]
    approach         [breakaway_rate_limit > 0: while the position rests behind the desired
                      motion and a breakaway in that direction was seen within LEVEL_AGE_S,
                      its level predicted (the last breakaway's measured P there, relative to
                      the load the last slide saw): P_d raised at once to breakaway_rate_band
                      short of it, then, within the band, the force rate below set to the
                      limit until the piston goes; otherwise, within the band of a level, the
                      rate capped at the limit; docs/control.md "Round 5"]
    slip brake       [slip_brake > 0: while the piston slips, |v_hat - v_d| > slip_brake_velocity
                      with |v_d| < SLOW_FACTOR slip_brake_velocity, the force rate
                      -slip_brake (v_hat - v_d) (|u_b| <= BRAKE_LIMIT_V) at valve level, its
                      integral held in P_d, faded out over BRAKE_FADE_S as the piston
                      re-sticks; docs/control.md "Round 6d"]
    force loop       B(p, sign u) u = M j_d + b_v a_d - A(p) + K_air v_d
                                      + k_f N(P_d - P_pred) + k_i int N(P_d - P_pred)
                                      [+ the breakaway pulse's rate] [+ the slip brake's]
                                      [+ dF_f(v_d)/dt, the calibrated friction's rate]
                     P_pred = P_hat + the force the commands in flight will make (predict_s)
                     [N: notch_hz > 0: a notch on the force error at the load cylinder's mode;
                      identity when off; docs/control.md "Round 6c"]
    pressure guard   the chamber being filled kept under pressure_ceiling
    u (V)            saturated; the integral held while saturated the same way

with P = S (p_P - p_N) the pneumatic force, dP/dt = A(p) + B(p, sign u) u - K_air(p) v
(eq. (1): A the flows at u = 0, B the valve's gain, K_air = k S^2 (p_P/V_P + p_N/V_N) the
chambers' air spring, 71.7 kN/m at 5.0157 bar and mid-stroke). The flow model linearises the
pressure dynamics only; the air spring is kept (``air_spring: keep``): only its part along the
desired motion, K_air v_d, is fed forward, so K_air (v - v_d) stays in the loop as a stiffness
that acts without the link's delay or the spool's lag. ``air_spring: cancel`` cancels it all
(K_air v), as the jerk-channel law does.

The predefined-time convergence: the nominal trajectory is the paper's (Theorem 1, the
``controller.q`` design, delta(t) from the measured x(0)), so the desired motion reaches the
reference at tF; the loops make y follow y_d. A load step is a step in F_hat, which the
estimator follows at its own rate (``controller.kalman.q_force_rate``): no impulse on a jerk
channel. While the piston sticks, F_hat follows P, so the loop integrates the position error
at the rate k_f M k_p: that, not an integrator of its own, is what breaks the piston loose
(and what limits the tracking at slow velocity, docs/control.md).

Recorded (epneu_rt/record/fields.py, in its units): ``u_n`` the force rate asked of the valve
over M (m/s^3, the jerk the loops ask for), ``delta_hat`` = -dF_hat/dt / M (m/s^3, the jerk
disturbance of eq. (3) with Psi in its estimated-acceleration form), ``sigma_star`` the
nominal sigma*(t); ``P_d``, ``P_hat``, ``F_hat`` are attributes for studies.

The gains come from :func:`cascade_gains` at arming (pole placement on the linearised
loop, with the air spring at the measured pressures).
"""
from __future__ import annotations

import math

from ..errors import DesignError
from .controller import _Base
from .model import friction_force, solve_input
from .shaping import NotchFilter, notch_coefficients


GUARD_BAND = 0.3e5    # Pa: the band below pressure_ceiling where the filling command fades out
STICK_HOLD_S = 0.1    # s: the friction's flip held at most this long if the piston does not slide
SLIDE_FACTOR = 3.0    # |v_hat| above this many stick_velocity: sliding, the load seen (flip_target last_slide)
GUARD_LOOKAHEAD = 0.005   # s: the link's delay (2 cycles) and the spool's lag (2 zeta / w_n = 3.7 ms)
REST_CYCLES = 10      # cycles the measured position stays within breakaway_detect: stuck, the detector armed
BREAKAWAY_DECAY_S = 0.01   # s: after the pulse, the drop handed back to F_hat (which follows it while sliding)
LEVEL_AGE_S = 0.2     # s: a breakaway level older than this (the teeth of one slow stretch are 40-100 ms apart) is not approached
SLOW_FACTOR = 1.0     # the slip brake acts while |v_d| is below this many slip_brake_velocity (the desired motion slow)
BRAKE_LIMIT_V = 3.0   # V: the slip brake's command at most (research/cascade_brake.py: 3 or 10 V, the same slip)
BRAKE_FADE_S = 0.01   # s: the slip brake's force, held in P_d, fades out over this once the slip has ended


def cascade_gains(force_bandwidth_hz, position_pole_hz, mode_damping, mass, viscous, air_stiffness,
                  force_integral_hz):
    """(k_f, k_p, k_d, k_i) placing the linearised loop's poles (no delay, ideal spool, exact
    states; :func:`closed_loop_polynomial`): k_f = 2 pi force_bandwidth_hz fixes the sum of
    the three poles at k_f + b_v/M; the slow real pole is -2 pi position_pole_hz, the pair
    (the air spring's mode, damped by the force loop) gets the damping ``mode_damping`` and
    the rest of the sum. ``air_stiffness`` (N/m) is the air spring the loop keeps (0 when it
    cancels it). k_f in 1/s, k_p in 1/s^2, k_d in 1/s (k_d < 0: part of the air spring's
    velocity feedback taken back), k_i = 2 pi force_integral_hz * k_f in 1/s^2.
    Pure: tested alone (tests/test_cascade.py)."""
    for name, v in (("force_bandwidth_hz", force_bandwidth_hz), ("position_pole_hz", position_pole_hz),
                    ("mode_damping", mode_damping)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
            raise DesignError(f"controller.cascade.{name} must be > 0, got {v!r}")
    if not (math.isfinite(force_integral_hz) and force_integral_hz >= 0.0):
        raise DesignError(f"controller.cascade.force_integral_hz must be >= 0, got {force_integral_hz!r}")
    k_f = 2.0 * math.pi * force_bandwidth_hz
    b = viscous / mass
    w1 = 2.0 * math.pi * position_pole_hz
    c2 = k_f + b
    if not w1 < c2:
        raise DesignError(f"controller.cascade.position_pole_hz ({position_pole_hz:g}) must be below "
                          f"(k_f + b_v/M)/2 pi = {c2 / (2.0 * math.pi):.4g} Hz (the poles' sum)")
    w2 = (c2 - w1) / (2.0 * mode_damping)
    c1 = 2.0 * mode_damping * w2 * w1 + w2 * w2
    c0 = w1 * w2 * w2
    k_d = (c1 - k_f * b - air_stiffness / mass) / k_f
    k_p = c0 / k_f
    return k_f, k_p, k_d, 2.0 * math.pi * force_integral_hz * k_f


def closed_loop_polynomial(k_f, k_p, k_d, mass, viscous, air_stiffness):
    """Coefficients [1, c2, c1, c0] of the linearised loop's characteristic polynomial in s
    (no delay, ideal spool, exact states and force estimate, no force integral), from
    M s^2 e + b_v s e = P' and s P' = -K s e + k_f (-M (k_p + k_d s) e - P'), K the air
    spring kept (N/m; 0 when cancelled)."""
    b = viscous / mass
    return [1.0, k_f + b, k_f * b + air_stiffness / mass + k_f * k_d, k_f * k_p]


def air_stiffness(model, y, p_P, p_N):
    """K_air = k S^2 (p_P/V_P + p_N/V_N), N/m: the chambers' air spring at (y, p_P, p_N)."""
    S = model.S
    return model.k * S * S * (p_P / (model.V0 + S * y) + p_N / (model.V0 - S * y))


class ForceCascade(_Base):
    """Position loop over a force loop, the paper's nominal trajectory as the desired motion."""

    kind = "force_cascade"

    def __init__(self, params, bench, reference, estimator, rate_hz, u_max):
        super().__init__(params, bench, reference, estimator, rate_hz, u_max)
        # the Kalman estimator filters P and estimates F and dF/dt; any other estimator: F_hat
        # = P - M a - b_v v from the measured P and the estimated a, v (exact states: exact)
        self._kalman = getattr(estimator, "name", None) == "kalman"
        c = self.cascade = params.cascade
        cascade_gains(c.force_bandwidth_hz, c.position_pole_hz, c.mode_damping, bench.mass, bench.friction,
                      0.0, c.force_integral_hz)     # the keys' checks, before arming
        self.keep_air_spring = c.air_spring == "keep"
        self.integral_limit = float(c.integral_limit)    # N
        self.predict_cycles = int(round(float(c.predict_s) / self.period))
        self.pressure_ceiling = float(c.pressure_ceiling)   # Pa absolute
        # the friction flip (docs/control.md, "The friction flip"): below stick_velocity the
        # piston is taken as stuck; 0 = off. It feeds the calibrated friction forward: with no
        # friction values (a bench not calibrated, the arming prediction's frictionless model)
        # there is none, and the loops run alone
        self.stick_velocity = float(c.stick_velocity) if self._comp_friction else 0.0    # m/s
        self.hold_cycles = int(round(STICK_HOLD_S / self.period))
        self.flip_from_slide = c.flip_target == "last_slide"
        # the breakaway pulse (docs/control.md, "Round 4"): the calibrated Stribeck drop taken out
        # of P at the valve, bypassing the force loop, when the measured position shows the piston
        # broke loose; it needs the friction values (no drop known: off)
        drop = self.f_static - self.f_coulomb if self._comp_friction else 0.0
        self.stribeck_drop = drop if drop > 0.0 else 0.0    # N
        self.pulse_cycles = int(round(float(c.breakaway_pulse_s) / self.period)) if self.stribeck_drop > 0.0 else 0
        self.breakaway_detect = float(c.breakaway_detect)    # m
        self.drop_decay = math.exp(-self.period / BREAKAWAY_DECAY_S)
        # the rate limit near the predicted breakaway (docs/control.md, "Round 5"): the bound
        # (research/cascade_breakaway_bound.py) says the slip grows with the force rate at the
        # moment the piston goes; the level is learnt from the breakaways themselves
        self.breakaway_rate_limit = float(c.breakaway_rate_limit)    # N/s
        self.breakaway_rate_band = float(c.breakaway_rate_band)      # N
        # the measured load force (docs/control.md, "Round 6a"): the load cell's reading,
        # low-passed, fed forward into P_d and given to the Kalman as a known input. Another
        # estimator (exact states: the arming prediction's) has F_hat = P - M a - b_v v, the
        # whole force, already: there the option changes nothing
        self.load_measured = c.load_force == "measured" and self._kalman
        self.load_gain = 1.0 - math.exp(-2.0 * math.pi * float(c.load_force_filter_hz) * self.period)
        # the slip brake (docs/control.md, "Round 6d"): a virtual air spring acting at the valve
        # while the piston slips, with the spool's and the link's lag only (not the force loop's)
        self.slip_brake = float(c.slip_brake)                    # N/m
        self.slip_brake_velocity = float(c.slip_brake_velocity)  # m/s
        self.brake_fade = math.exp(-self.period / BRAKE_FADE_S)
        self.brake_rate_max = 0.0    # N/s: BRAKE_LIMIT_V through the valve's gain at arming
        if self._comp_valve:
            # tried (the calibrated offset and dead band inverted): no better on the twin
            # (docs/control.md); a value given would be silently unused
            raise DesignError("controller.compensation: kind force_cascade uses no valve compensation "
                              "(set valve_offset and valve_dead_zone to 0)")
        # across a stall (docs/control.md, "Round 6b"): F_hat held, not moved with P (the held
        # command moved P). The Kalman's state only: another estimator (the arming prediction's
        # exact states) has no force state to hold, and re-synchronises as before
        self.gap_hold_force = c.gap_force == "hold" and self._kalman
        # the notch on the force error at the load cylinder's mode (docs/control.md, "Round 6c");
        # off: an identity never stepped, so the loop is the one without it bit for bit
        self.notch_on = float(c.notch_hz) > 0.0
        self.notch = NotchFilter(notch_coefficients(float(c.notch_hz), float(c.notch_width), float(c.notch_depth),
                                                    self.period) if self.notch_on else (1.0, 0.0, 0.0, 0.0, 0.0))
        self.mass = bench.mass
        self.bv = bench.friction
        self._reset_cascade()

    def _reset_cascade(self):
        self.P_d = self.P_hat = self.F_hat = 0.0
        self.force_integral = 0.0
        self._err_applied = 0.0
        self.P_pred = 0.0
        self._rate_hist = [0.0] * self.predict_cycles
        self._hist_i = 0
        self.F_held = self.F_off = self._vd_prev = 0.0
        self._hold_left = 0
        self.stuck = False
        self.F_load_slide = 0.0
        self.drop_offset = self.pulse_step = self.rest_position = 0.0
        self._rest = self._pulse_left = 0
        self.breakaway_armed = False
        self.breakaways = 0
        # the breakaway levels, P at the last breakaway upwards / downwards less the load the
        # last slide saw then (N); NaN: none seen yet, no limit in that direction
        self.level_up = self.level_down = math.nan
        self.t_level_up = self.t_level_down = -1.0e9
        self.rate_capped = False
        self.F_meas_lp = 0.0    # N: the load cell's reading low-passed (0 with load_force estimate)
        self.notch.reset()
        self._flip_late = 0
        self._flip_before = 0.0
        self.brake_offset = self.brake_rate = 0.0
        self.braking = False

    def _arm_extra(self, x0):
        self._reset_cascade()

    def arm(self, t0, m0):
        """Design for the measured x(0) (the nominal trajectory) and place the loop's poles for
        the air spring at the measured pressures (:func:`cascade_gains`)."""
        design = super().arm(t0, m0)
        c = self.cascade
        self.air_stiffness0 = air_stiffness(self.model, m0.position, m0.p_P, m0.p_N) if self.keep_air_spring else 0.0
        self.k_f, self.k_p, self.k_d, self.k_i = cascade_gains(
            c.force_bandwidth_hz, c.position_pole_hz, c.mode_damping, self.mass, self.bv,
            self.air_stiffness0, c.force_integral_hz)
        design["cascade"] = {"k_f": self.k_f, "k_p": self.k_p, "k_d": self.k_d, "k_i": self.k_i,
                             "air_stiffness": self.air_stiffness0}
        if self.load_measured:
            f0 = m0.load_force
            # the filter starts on the reading; none (NaN): at 0, the Kalman's force holds it all
            self.F_meas_lp = f0 if f0 == f0 else 0.0
            self.estimator.take_known(self.F_meas_lp)
        if self.slip_brake > 0.0:
            # B = M phi, the valve's force gain at the measured pressures (mean of both signs)
            _psi, phi_p, phi_n = self.model.psi_phi(m0.position, 0.0, m0.p_P, m0.p_N, 0.0, 0.0)
            self.brake_rate_max = BRAKE_LIMIT_V * self.mass * 0.5 * (phi_p + phi_n)
        return design

    def step(self, t, m):
        """One cycle at loop time t with measurement m; returns saturated u (V)."""
        tr = t - self.t0
        dt = self._cycle_dt(t, m)    # a stall: the estimator restarts on this sample, the integral is held
        gap = self.gap
        est = self.estimator
        if gap:
            self._rate_hist = [0.0] * self.predict_cycles   # the commands of the gap are long done
        y_r, yd_r, ydd_r, yddd_r = self.reference.at(tr)
        if self.load_measured:
            y, v, a = self._load_known(m, dt)
        else:
            y, v, a = est.step(m, dt)
        if self._kalman:
            F_hat, P_hat, F_rate = est.force, est.pneumatic_force, est.force_rate
        else:
            P_hat = self.model.S * (m.p_P - m.p_N)
            F_hat = P_hat - self.mass * a - self.bv * v
            F_rate = 0.0
        F_rest = F_hat      # what the friction flip holds: with the measured load, not the load
        if self.load_measured:
            F_hat = F_rest + self.F_meas_lp
        self.F_hat = F_hat
        self.y_ref, self.y_hat, self.v_hat = y_r, y, v
        self.sigma, self.sigma_dot, self.sigma_ddot = y - y_r, v - yd_r, a - ydd_r

        # desired motion: the paper's nominal trajectory on its own clock
        self._desired(tr)
        xs1, xs2, xs3, us = self.xs1, self.xs2, self.xs3, self.us
        v_d = yd_r + xs2
        a_d = ydd_r + xs3
        j_d = yddd_r + us
        e = y - y_r - xs1
        e_dot = v - v_d

        # position loop -> desired force (N)
        M = self.mass
        P_d = M * (a_d - self.k_p * e - self.k_d * e_dot) + self.bv * v_d + F_hat
        if self.stick_velocity > 0.0:
            P_d = self._friction_flip(P_d, F_rest, v, v_d if self.f_mode != 1 else yd_r)
        pulse_rate = 0.0
        v_want = v_d if self.f_mode != 1 else yd_r
        if self.pulse_cycles or self.breakaway_rate_limit > 0.0:
            pulse_rate = self._breakaway(m.position, v_want, P_hat, tr)
            P_d += self.drop_offset
        if self.slip_brake > 0.0:
            self._slip_brake(e, v, v_d)
            P_d += self.brake_offset
        self.P_d = P_d
        # force loop (N/s): feed-forward of the desired motion's force rate, proportional and
        # integral action on the filtered force error
        self.P_hat = P_hat
        # predict P through the link's delay and the spool's lag: add the force change the
        # commands still in flight will make (their flow rate, as the model gives it)
        hist = self._rate_hist
        P_pred = P_hat
        if hist:
            P_pred += dt * sum(hist)
        self.P_pred = P_pred
        err = P_d - P_pred
        if self.notch_on:
            # the gain out at the carriage's mode on the load cylinder's air spring (~30 Hz), the
            # loop below ~15 Hz as it was; a stall's gap is not a signal to filter
            if gap:
                self.notch.reset()
            err = self.notch.step(err)
        # (not dF_hat/dt: the estimate's rate is its noisiest output; fed forward it made a
        # 2 V rms command on the twin)
        rate = M * j_d + self.bv * a_d + self.k_f * err + self.k_i * self.force_integral + pulse_rate
        if self._comp_friction and not self.stick_velocity > 0.0:
            rate += self._friction_rate(dt, gap, v_d, yd_r, v)
        if self.breakaway_rate_limit > 0.0:
            rate = self._approach(rate, P_pred, P_d, e, v_want, tr)
        if self.slip_brake > 0.0:
            rate += self.brake_rate
        self._err_applied = err
        self.u_n = rate / M
        self.delta_hat = -F_rate / M
        self.u_d = -self.delta_hat

        # the flow model: dP/dt = S krT (phi_P/V_P - phi_N/V_N) - K_air v + B u
        model = self.model
        psi, phi_p, phi_n = model.psi_phi(y, v, m.p_P, m.p_N, 0.0, 0.0)
        # psi_phi's Psi (accel = 0, jerk_ref = 0) is (flows - K_air v)/M; keep the air spring
        # by putting its part along v - v_d back
        if self.keep_air_spring:
            psi += air_stiffness(model, y, m.p_P, m.p_N) * (v - v_d) / M
        self.psi, self.phi_pos, self.phi_neg = psi, phi_p, phi_n
        u = solve_input(psi, phi_p, phi_n, rate / M)
        # each chamber stays below pressure_ceiling as it will be when this command acts,
        # GUARD_LOOKAHEAD s on (the compression by the motion, k p S v / V, is the fast part
        # when a load step drives the piston in): within GUARD_BAND of the ceiling the command
        # that fills it is capped, and past it the command empties it (u > 0 fills P, u < 0
        # fills N). The supervisor's pressure limit is a fault; a stiff answer to a large load
        # step must not reach it.
        kSv = model.k * model.S * v * GUARD_LOOKAHEAD
        room_P = self.pressure_ceiling - m.p_P * (1.0 - kSv / (model.V0 + model.S * y))
        room_N = self.pressure_ceiling - m.p_N * (1.0 + kSv / (model.V0 - model.S * y))
        if room_P < GUARD_BAND:
            cap = self.u_max * room_P / GUARD_BAND
            if u > cap:
                u = cap
        if room_N < GUARD_BAND:
            cap = -self.u_max * room_N / GUARD_BAND
            if u < cap:
                u = cap
        self.u_unsat = u
        lim = self.u_max
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        self.saturated = u != self.u_unsat
        if hist:
            # the force rate this command makes (the flows and the valve, along the desired motion)
            hist[self._hist_i] = M * (psi + (phi_p if u >= 0.0 else phi_n) * u)
            self._hist_i = (self._hist_i + 1) % len(hist)
        self._integrate(dt)
        self.applied(u)
        return u

    def _load_known(self, m, dt):
        """The Kalman step with the load cell's reading as a known input (``load_force:
        measured``): the reading low-passed at load_force_filter_hz (F_meas_lp, N), which
        goes into P_d too. No reading (NaN: no load cell on this bench, or none yet) is no
        fault: the filtered force is held and the Kalman's force state takes the load's
        changes over, as with ``load_force: estimate``."""
        f = m.load_force
        if f == f:
            self.F_meas_lp += self.load_gain * (f - self.F_meas_lp)
        return self.estimator.step_known(m, dt, self.F_meas_lp)

    def _friction_flip(self, P_d, F_hat, v, v_d):
        """The friction's flip fed forward at a reversal of the desired motion (N): if the
        piston sticks (|v_hat| < stick_velocity) when v_d changes sign, the force estimate is
        held at its value then and P_d steps by -(F_c + F_s) sign(v_d before) (the calibrated
        friction, one side to the other), until the piston slides (F_hat takes over: it
        then holds the friction of the new direction) or STICK_HOLD_S has passed (F_hat, which
        followed P meanwhile, takes over where the step left P). With ``flip_target:
        last_slide`` the held force is the load the last slide saw (F_hat - F_f(v_hat), the
        calibrated Stribeck curve, while |v_hat| > SLIDE_FACTOR stick_velocity) and the step
        is the breakaway F_s alone: the level that just breaks the piston loose in the new
        direction, whatever the seals held while it stuck before the reversal. With
        ``load_force: measured``, F_hat here is the Kalman's rest (the load cell's force
        stays live in P_d): the load the last slide saw is the reading now plus that rest."""
        sv = self.stick_velocity
        prev = self._vd_prev
        self._vd_prev = v_d
        moving = v > sv or v < -sv
        if (self.flip_from_slide or self.breakaway_rate_limit > 0.0) and (v > SLIDE_FACTOR * sv or v < -SLIDE_FACTOR * sv) \
                and not (self.notch_on and v * v_d <= 0.0):
            # sliding: F_hat holds the load and the seals' friction at v; the load alone. With the
            # notch, only a slide along the wanted motion: the carriage's rebound after a slip (its
            # mode, no longer driven by the force loop, rings; docs/control.md "Round 6c") turns
            # F_f(v) round for a few ms while F_hat has not followed: the load read then is 2 F_c off
            self.F_load_slide = F_hat - friction_force(v, self.f_coulomb, self.f_static, self.f_stribeck,
                                                       self.f_smoothing)[0]
        if self._hold_left > 0:
            if moving:
                self._hold_left = 0
            else:
                self._hold_left -= 1
                self.stuck = True
                return P_d - F_hat + self.F_held + self.F_off
        self.stuck = False
        reversal = (prev > 0.0 and v_d < 0.0) or (prev < 0.0 and v_d > 0.0)
        if self.notch_on:
            # with the notch the carriage's slips ring longer: a reversal that comes while it
            # slips is kept for STICK_HOLD_S and flipped at the first cycle it sticks (without the
            # notch a reversal met while moving is let go, as before)
            if reversal and moving:
                self._flip_late = self.hold_cycles
                self._flip_before = prev
            elif self._flip_late > 0:
                self._flip_late -= 1
                if not moving and not reversal:
                    reversal = True
                    prev = self._flip_before
                    self._flip_late = 0
        if not moving and reversal:
            self._hold_left = self.hold_cycles
            if self.flip_from_slide:
                # the load as the last slide saw it, and the breakaway in the new direction:
                # the force that just breaks the piston loose, whatever the seals held while
                # it stuck before the reversal
                self.F_held = self.F_load_slide
                self.F_off = -self.f_static if prev > 0.0 else self.f_static
            else:
                self.F_held = F_hat
                self.F_off = -(self.f_coulomb + self.f_static) if prev > 0.0 else (self.f_coulomb + self.f_static)
            self.stuck = True
            return P_d - F_hat + self.F_held + self.F_off
        return P_d

    def _breakaway(self, position, v_want, P_hat, tr):
        """The breakaway pulse: the valve-level force rate (N/s) that takes the calibrated
        Stribeck drop F_s - F_c out of P within breakaway_pulse_s, fired on the first cycle the
        measured position has moved breakaway_detect from where the piston came to rest; the
        same drop is held in P_d (``drop_offset``) so that the force loop does not put it back,
        then handed to F_hat over BREAKAWAY_DECAY_S as the piston slides. Back at rest the offset
        is gone (while stuck F_hat follows P: an offset in P_d would be integrated) and the
        detector re-arms at the rest position. Every detected breakaway also records its level
        for the rate limit (:meth:`_rate_limit`): P_hat then, less the load the last slide saw.
        With breakaway_pulse_s 0 there is no pulse, only the detector and the levels."""
        rate = 0.0
        if self._pulse_left > 0:
            self._pulse_left -= 1
            self.drop_offset += self.pulse_step
            rate = self.pulse_step / self.period
        else:
            self.drop_offset *= self.drop_decay
        moved = position - self.rest_position
        if -self.breakaway_detect < moved < self.breakaway_detect:
            self._rest += 1
            if self._rest == REST_CYCLES:
                # still for REST_CYCLES: stuck (by the position, not v_hat and its noise); the
                # drop's offset goes (F_hat follows P while stuck) and the detector arms here
                self.breakaway_armed = True
                self.drop_offset = 0.0
        else:
            if self.breakaway_armed:
                if moved > 0.0:
                    self.level_up = P_hat - self.F_load_slide - self.F_meas_lp
                    self.t_level_up = tr
                else:
                    self.level_down = P_hat - self.F_load_slide - self.F_meas_lp
                    self.t_level_down = tr
            if self.pulse_cycles and self.breakaway_armed and self._pulse_left == 0 \
                    and -self.f_stribeck < v_want < self.f_stribeck:
                self.breakaways += 1
                self.pulse_step = (-self.stribeck_drop if moved > 0.0 else self.stribeck_drop) / self.pulse_cycles
                self._pulse_left = self.pulse_cycles - 1
                self.drop_offset += self.pulse_step
                rate = self.pulse_step / self.period
            self.breakaway_armed = False
            self.rest_position = position
            self._rest = 0
        return rate

    def _approach(self, rate, P_pred, P_d, e, v_want, tr):
        """The force rate (N/s) near a predicted breakaway, while the piston rests (the
        breakaway detector armed). The bound (research/cascade_breakaway_bound.py) says the
        slip grows with the force rate at the moment the piston goes, and the stuck time costs
        v_ref x its length: so fast to the level, slow across it. The level for direction d is
        the last breakaway's there plus the load the last slide saw (the load's drift since
        allowed for). If the piston rests behind the desired motion (d = sign v_want, d e < 0)
        and that level is fresh (LEVEL_AGE_S): more than breakaway_rate_band short of it, P_d
        is raised to band short of it (the force loop's rate k_f); within the band or past it,
        the rate is d breakaway_rate_limit until the piston goes. Otherwise a rate past the
        limit is capped within the band of a known level in its direction. Far from a level,
        sliding, or none seen yet: the rate as the loops ask it."""
        self.rate_capped = False
        if not self.breakaway_armed:
            return rate
        lim = self.breakaway_rate_limit
        band = self.breakaway_rate_band
        d = 0.0
        level = math.nan
        if v_want > 0.0 and e < 0.0 and tr - self.t_level_up < LEVEL_AGE_S:
            d = 1.0
            level = self.level_up + self.F_load_slide + self.F_meas_lp
        elif v_want < 0.0 and e > 0.0 and tr - self.t_level_down < LEVEL_AGE_S:
            d = -1.0
            level = self.level_down + self.F_load_slide + self.F_meas_lp
        if d != 0.0 and level == level:
            if d * (level - P_pred) > band:
                floor = level - d * band
                if d * (floor - P_d) > 0.0:
                    # P_d raised to the floor: the force loop's share of the difference (its
                    # integral keeps the law's own error: step() sets _err_applied after this)
                    rate += self.k_f * (floor - P_d)
                    self.P_d = floor
                return rate
            self.rate_capped = True
            return d * lim
        if rate > lim:
            level = self.level_up + self.F_load_slide + self.F_meas_lp
            if level == level and P_pred > level - band:
                self.rate_capped = True
                return lim
        elif rate < -lim:
            level = self.level_down + self.F_load_slide + self.F_meas_lp
            if level == level and P_pred < level + band:
                self.rate_capped = True
                return -lim
        return rate

    def _slip_brake(self, e, v, v_d):
        """The slip brake: while the piston slips against a slow desired motion (|v_hat - v_d| >
        slip_brake_velocity, |v_d| < SLOW_FACTOR slip_brake_velocity) and will be past the
        desired position when the brake acts (e + (v_hat - v_d) GUARD_LOOKAHEAD of the same sign
        as the slip: a slip that catches up with y_d is left alone), the force rate (N/s)
        ``brake_rate`` = -slip_brake (v_hat - v_d), bounded at brake_rate_max (BRAKE_LIMIT_V),
        goes to the valve beside the force loop's: dP/dt = -K_b (v - v_d), a virtual air spring
        with the spool's and the link's lag only. Its integral is held in P_d
        (``brake_offset``) so that the force loop does not take it back at k_f; once the slip
        has ended the offset fades over BRAKE_FADE_S (the piston re-sticking, F_hat follows P:
        an offset left in P_d would be integrated). Off the slide nothing acts: the loop's
        small-signal margins at rest are the placed ones (research/cascade_brake.py)."""
        slip = v - v_d
        thr = self.slip_brake_velocity
        lim = self.brake_rate_max
        ahead = (e + slip * GUARD_LOOKAHEAD) * slip > 0.0
        self.braking = (slip > thr or slip < -thr) and ahead and -SLOW_FACTOR * thr < v_d < SLOW_FACTOR * thr
        if self.braking:
            rate = -self.slip_brake * slip
            if rate > lim:
                rate = lim
            elif rate < -lim:
                rate = -lim
            self.brake_rate = rate
            self.brake_offset += rate * self.period
        else:
            self.brake_rate = 0.0
            self.brake_offset *= self.brake_fade

    def _friction_rate(self, dt, gap, v_d, yd_r, v):
        """The rate of the calibrated seal friction (controller.compensation: Coulomb and
        breakaway from epneu-calibrate) along the velocity the law wants (N/s;
        ``friction_velocity``: nominal = the desired motion v_d, reference = y_ref', estimated
        = v_hat), fed forward as a force rate: its sum over a reversal of the desired motion
        is the change of friction, F_f(after) - F_f(before). As a rate, not a force: while
        the piston sticks, F_hat follows P, so a force added to P_d would be added again every
        cycle; a rate adds it once, and while the piston slides F_hat takes it over."""
        mode = self.f_mode
        vf = v_d if mode == 0 else (yd_r if mode == 1 else v)
        F, _dF = friction_force(vf, self.f_coulomb, self.f_static, self.f_stribeck, self.f_smoothing)
        prev = self._f_prev
        self._f_prev = F
        self.friction_hat = F
        if gap or prev != prev or not dt > 0.0:
            return 0.0
        return (F - prev) / dt

    def _integrate(self, dt):
        """The force loop's integral, clamped (no wind-up against saturation: held while
        saturated in the direction of the error)."""
        if self.k_i == 0.0:
            return
        err = self._err_applied
        if self.rate_capped:
            return    # the valve was asked less than the loop wanted: no wind-up either
        if self.saturated and (err > 0.0) == (self.u_unsat > 0.0):
            return
        fi = self.force_integral + dt * err
        lim = self.integral_limit
        if fi > lim:
            fi = lim
        elif fi < -lim:
            fi = -lim
        self.force_integral = fi

    def applied(self, u):
        """What was really sent (V): the loop says so when it sent the safe state instead."""
        self.u = u
        self.opening = u


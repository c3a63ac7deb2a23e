"""Controllers: the paper's ISMC and the comparison controller [18].

Lifecycle (ros2_control's configure -> activate, in two methods)::

    ctl = build_controller(cfg)    # gains, Riccati, observer: everything that does not need x(0)
    design = ctl.arm(t0, m0)        # design for the measured x(0): delta(0), nominal trajectory
    u = ctl.step(t, m)              # every cycle; returns u (V) after saturation
    ctl.applied(u_out)              # if the loop sent something else (safe state), say so

After each step the intermediate signals are attributes (``sigma``,
``sigma_dot``, ``sigma_ddot``, ``u_n``, ``u_d``, ``delta_hat``, ...) for the
recorder; nothing is allocated for them.

``ismc`` (eqs. 4, 14, 15): u = (-Psi + u_n + u_d) / Phi, u_d = -Delta_hat from
the super-twisting observer. With ``controller.tracking_q`` set, the nominal
part is the two-degree-of-freedom form u_n = u*(t) - K (x - x*(t)) around the
paper's nominal trajectory (x*, u*) propagated from x(0) - identical to the
paper's law when x = x*, but with a stiff correction for what the observer
leaves (see docs/control.md). ``tracking_q: null`` is the law as printed.

``ism_sign`` ([18], Laghrouche, Plestan & Glumineau 2007): same nominal, plus
integral sliding s = x3 - x3(0) - int(u_n) and u_1 = -G sign(s).
"""
from __future__ import annotations

import math

from . import design as dm
from . import reference as refmod
from ..errors import DesignError
from .estimators import SuperTwistingObserver, make_estimator
from .model import (BenchModel, BenchParams, controller_model_section, dead_zone, dead_zone_inverse,
                    friction_force, solve_input)
from .params import section


def _parts(cfg) -> tuple:
    """A controller's constructor arguments from a validated configuration (a mapping of its shape)."""
    params = section(cfg["controller"])
    bench = BenchParams.from_config(controller_model_section(cfg["plant"], cfg["controller"]["model"]))
    rate_hz = cfg["loop"]["rate_hz"]
    estimator = make_estimator(params.estimator, params, bench, 1.0 / rate_hz, cfg["sensors"]["ideal"])
    return params, bench, refmod.from_config(cfg["reference"]), estimator, rate_hz, cfg["limits"]["u_max"]


class _Base:
    """The common part. ``params``: the ``controller`` section (the schema's
    ``ControllerSection``, read by attribute here; :mod:`.params`);
    ``bench``: the controller's model of the bench (:class:`~.model.BenchParams`);
    ``reference``: y_ref(t) (:mod:`.reference`); ``estimator``: the state estimator
    (:func:`.estimators.make_estimator`); ``rate_hz``: the loop's rate; ``u_max``: the
    saturation (V). :func:`build_controller` makes them from a configuration, and so does
    :meth:`from_config` for one kind (``ISMC.from_config(cfg)``)."""

    kind = "base"

    @classmethod
    def from_config(cls, cfg):
        """This kind of controller from a validated configuration (a mapping of its shape): the
        constructor's arguments made once, by :func:`_parts`, for every kind."""
        return cls(*_parts(cfg))

    def __init__(self, params, bench, reference, estimator, rate_hz, u_max):
        self.period = 1.0 / rate_hz
        self._dt_max = 5.0 * self.period
        self.tf = float(params.tf)
        if not self.tf > 0:
            raise DesignError(f"controller.tf must be > 0, got {self.tf}")
        self.u_max = float(u_max)
        self.model = BenchModel(bench)
        self.reference = reference
        self.estimator = estimator
        self.use_accel = params.psi_form == "estimated_acceleration"
        self.M = dm.riccati(params.q)
        self._m = [float(v) for v in self.M[2]]  # B'M
        tq = params.tracking_q
        self.K = [float(v) for v in dm.lqr_gain(tq)] if tq is not None else None
        self.traj = None
        # controller.compensation (docs/control.md, "Compensation"): all off by default, and then
        # nothing below changes a single operation of the law
        comp = params.compensation
        self.valve_offset = float(comp.valve_offset)
        self.valve_dead_zone = float(comp.valve_dead_zone)
        self._comp_valve = self.valve_offset != 0.0 or self.valve_dead_zone != 0.0
        self.f_coulomb = float(comp.coulomb_friction)
        self.f_static = float(comp.static_friction)
        self.f_stribeck = float(comp.stribeck_velocity)
        self.f_smoothing = float(comp.friction_smoothing)
        self.f_mode = {"nominal": 0, "reference": 1, "estimated": 2}[comp.friction_velocity]
        self._comp_friction = self.f_coulomb > 0.0 or self.f_static > 0.0
        self._inv_M = 1.0 / bench.mass
        self.gap_hold_force = False     # a kind that wants F_hat held across a gap sets it
        self._reset_signals()

    def _reset_signals(self):
        self.t0 = 0.0
        self.t_prev = None
        self.sigma = self.sigma_dot = self.sigma_ddot = 0.0
        self.y_ref = self.y_hat = self.v_hat = 0.0
        self.u_n = self.u_d = self.delta_hat = 0.0
        self.sigma_star = 0.0
        self.psi = 0.0
        self.phi_pos = self.phi_neg = 1.0
        self.u_unsat = self.u = 0.0
        self.saturated = False
        self.after_tf = self.gap = False
        self.xs1 = self.xs2 = self.xs3 = self.us = self.b_delta = 0.0
        self._ubar_applied = 0.0
        self.gaps = 0
        self.friction_hat = 0.0
        self._f_prev = math.nan
        self.opening = 0.0

    # --- arming -------------------------------------------------------------
    def initial_state(self, t0: float, m0) -> list[float]:
        """x(0) = [sigma, sigma', sigma''] from the first measurement (rest if v, a unmeasured)."""
        yr, ydr, yddr, _ = self.reference.at(0.0)
        v = 0.0 if math.isnan(m0.velocity) else m0.velocity
        a = 0.0 if math.isnan(m0.acceleration) else m0.acceleration
        return [m0.position - yr, v - ydr, a - yddr]

    def arm(self, t0: float, m0) -> dict:
        """Design for the measured x(0); returns the design summary (tf, x0, M, delta0)."""
        self._reset_signals()
        self.t0 = float(t0)
        self.estimator.reset(m0)
        x0 = self.initial_state(t0, m0)
        self.traj = dm.NominalTrajectory(self.M, self.tf, x0, self.period)
        self.x0 = x0
        self._arm_extra(x0)
        return {"kind": self.kind, "tf": self.tf, "x0": list(x0), "M": self.M.tolist(),
                "delta0": self.traj.delta0.tolist(), "tracking_K": self.K, "period": self.period}

    def _arm_extra(self, x0):
        pass

    # --- per cycle ----------------------------------------------------------
    def _cycle_dt(self, t, m):
        """This cycle's interval (s) from the loop times; after a gap (a stall, skipped
        cycles: dt > 5 periods) ``self.gap`` is set, the estimator re-synchronised on this
        sample and one period returned. Shared by every kind."""
        t_prev = self.t_prev
        dt = self.period if t_prev is None else t - t_prev
        gap = self.gap = dt > self._dt_max
        if gap:
            # the discrete estimators are valid for a few periods, not for the whole interval
            # (a step of 0.1 s winds the observer up and destabilises the differentiator).
            # Re-synchronise them on this sample and go on with one period; the nominal
            # trajectory keeps the real time (tF is absolute).
            self.gaps += 1
            resync = getattr(self.estimator, "resync", None)
            if resync is None:
                self.estimator.reset(m)
            elif self.gap_hold_force:
                resync(m, True)     # the force estimate held (force_cascade's gap_force: hold)
            else:
                resync(m)
            dt = self.period
        self.t_prev = t
        return dt

    def _desired(self, tr):
        """The paper's nominal trajectory (Theorem 1) at time tr since arming, on its own clock:
        sets ``xs1, xs2, xs3`` (sigma*, its two derivatives), ``us`` (u*(t), m/s^3) and
        ``b_delta`` (B' delta(t), m/s^3), all 0 after tF, and ``after_tf``, ``sigma_star``. Shared by every kind (the trajectory's
        ``values()`` written out: same operations in the same order)."""
        traj = self.traj
        k = int(tr / self.period + 0.5)
        while traj.k < k:
            traj.advance()
        after_tf = self.after_tf = traj.k > traj._n_tf
        if after_tf:
            self.xs1 = self.xs2 = self.xs3 = self.us = self.b_delta = 0.0
        else:
            st = traj.state
            xs1, xs2, xs3 = st[0], st[1], st[2]
            m3 = traj._m3
            self.b_delta = st[5]
            self.us = -(m3[0] * xs1 + m3[1] * xs2 + m3[2] * xs3) + st[5]
            self.xs1, self.xs2, self.xs3 = xs1, xs2, xs3
        self.sigma_star = self.xs1

    def step(self, t, m):
        """One control cycle at loop time t with measurement m; returns saturated u (V).

        Hot path, top to bottom: the interval (:meth:`_cycle_dt`), reference and estimate,
        the desired motion (:meth:`_desired`), nominal part, robust term, the jerk channel
        inverted, saturation.
        """
        tr = t - self.t0
        dt = self._cycle_dt(t, m)
        gap = self.gap
        # reference and state estimate
        y_r, yd_r, ydd_r, yddd_r = self.reference.at(tr)
        y, v, a = self.estimator.step(m, dt)
        x1, x2, x3 = y - y_r, v - yd_r, a - ydd_r
        if gap:
            self._on_gap(x1, x2, x3)
        self.y_ref, self.y_hat, self.v_hat = y_r, y, v
        self.sigma, self.sigma_dot, self.sigma_ddot = x1, x2, x3

        # nominal part (eq. 14), on the nominal trajectory's own clock
        self._desired(tr)
        after_tf = self.after_tf
        K = self.K
        xs1, xs2, xs3, us = self.xs1, self.xs2, self.xs3, self.us
        if K is not None:
            u_n = us - (K[0] * (x1 - xs1) + K[1] * (x2 - xs2) + K[2] * (x3 - xs3))
        else:
            mm = self._m
            u_n = -(mm[0] * x1 + mm[1] * x2 + mm[2] * x3)
            if not after_tf:
                u_n += self.b_delta  # B' delta(t)
        self.u_n = u_n

        # disturbance-rejection part
        u_d = self._robust_term(x1, x2, x3, dt)
        self.u_d = u_d
        ubar = u_n + u_d

        # invert the jerk channel, eq. (4), sign-consistently, then saturate
        psi, phi_p, phi_n = self.model.psi_phi(y, v, m.p_P, m.p_N, yddd_r, a if self.use_accel else None)
        if self._comp_friction:
            psi -= self._friction_jerk(dt, gap, xs2, yd_r, v)
        self.psi, self.phi_pos, self.phi_neg = psi, phi_p, phi_n
        u = solve_input(psi, phi_p, phi_n, ubar)
        if self._comp_valve:
            # the opening u the law asks for, as a command through the valve's null offset and
            # dead band: opening = dead_zone(command + offset)
            u = dead_zone_inverse(u, self.valve_dead_zone) - self.valve_offset
        self.u_unsat = u
        lim = self.u_max
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        self.saturated = u != self.u_unsat
        self.applied(u)
        return u

    def applied(self, u):
        """Tell the controller what was really applied over the coming interval (anti-windup).
        ``u`` is the command sent (V); with valve compensation the opening it gives is
        dead_zone(u + valve_offset)."""
        self.u = u
        if self._comp_valve:
            u = dead_zone(u + self.valve_offset, self.valve_dead_zone)
        self.opening = u
        self._ubar_applied = self.psi + (self.phi_pos if u >= 0.0 else self.phi_neg) * u

    def _friction_jerk(self, dt, gap, xs2, yd_r, v):
        """The jerk the modelled seal friction adds over this interval, -dF_f/dt / M, as a
        difference of the smoothed Stribeck force along the chosen motion (so its sum is
        F_f(now) - F_f(arming): no drift). ``nominal``: the nominal trajectory's motion
        x*(t) + y_ref(t) (the motion the law asks for, rest at arming); ``reference``: y_ref(t);
        ``estimated``: the estimator's v."""
        mode = self.f_mode
        if mode == 0:
            vf = xs2 + yd_r
        elif mode == 1:
            vf = yd_r
        else:
            vf = v
        F, _dF = friction_force(vf, self.f_coulomb, self.f_static, self.f_stribeck, self.f_smoothing)
        prev = self._f_prev
        self._f_prev = F
        self.friction_hat = F
        if gap or prev != prev or not dt > 0.0:
            return 0.0
        return (F - prev) * self._inv_M / dt

    def _robust_term(self, x1, x2, x3, dt):
        raise NotImplementedError

    def _on_gap(self, x1, x2, x3):
        """After a gap in the samples: re-synchronise the robust term on the state x (held
        disturbance estimate, no integration of a stale error)."""


class ISMC(_Base):
    """The paper's controller: predefined-time nominal + super-twisting disturbance observer."""

    kind = "ismc"

    def __init__(self, params, bench, reference, estimator, rate_hz, u_max):
        super().__init__(params, bench, reference, estimator, rate_hz, u_max)
        o = params.observer
        self.observer = SuperTwistingObserver(o.k1, o.k2, o.G, o.rho, o.discretisation)

    def _arm_extra(self, x0):
        self.observer.reset(x0)

    def _robust_term(self, x1, x2, x3, dt):
        self.delta_hat = self.observer.step((x1, x2, x3), self._ubar_applied, dt)
        return -self.delta_hat  # eq. (15)

    def _on_gap(self, x1, x2, x3):
        self.observer.resync((x1, x2, x3))


class ISMSign(_Base):
    """[18]: the same nominal with a discontinuous integral sliding term u_1 = -G sign(s)."""

    kind = "ism_sign"

    def __init__(self, params, bench, reference, estimator, rate_hz, u_max):
        super().__init__(params, bench, reference, estimator, rate_hz, u_max)
        self.gain = float(params.sign_gain)

    def _arm_extra(self, x0):
        self._x3_0 = x0[2]
        self._int_un = 0.0
        self._un_prev = 0.0
        self.s = 0.0

    def _on_gap(self, x1, x2, x3):
        # keep s where it was: its integral of u_n over the gap is not known
        self._x3_0 = x3 - self._int_un - self.s

    def _robust_term(self, x1, x2, x3, dt):
        self._int_un += dt * self._un_prev
        self._un_prev = self.u_n
        s = x3 - self._x3_0 - self._int_un
        self.s = s      # the integral sliding variable (m/s^2)
        u_1 = -self.gain if s > 0.0 else (self.gain if s < 0.0 else 0.0)
        # what stands in for the disturbance estimate: u_d = -delta_hat as for ismc (eq. 15),
        # so the log's u_d is derived from delta_hat for both kinds (epneu_rt/record/fields.py)
        self.delta_hat = -u_1
        return u_1


KINDS = {"ismc": ISMC, "ism_sign": ISMSign}


def build_controller(cfg) -> _Base:
    """The configured controller, from a validated configuration (a mapping of its shape)."""
    parts = _parts(cfg)
    if parts[0].kind == "force_cascade":
        from .cascade import ForceCascade  # the force cascade (issue 24), its own module

        return ForceCascade(*parts)
    return KINDS[parts[0].kind](*parts)

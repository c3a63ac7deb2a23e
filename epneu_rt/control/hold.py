"""The serving daemon's idle hold (``serve.idle: hold``): a low-gain position hold between
experiments.

Why: 0 V on both valves is their *nominal* centre; a real valve's null offset (the twin's
30 mV, ``plant.valve.offset``) keeps a small flow open, and the piston creeps into an end stop
(0.45 mm/s on configs/sim.yaml, ``stroke_limit`` after 170 s; issue 25). The hold keeps the
piston where it was when the segment started (where the daemon found it, or where the last
experiment left it) with a proportional law on the position error and a little damping:

    opening = -kp (y - y_hold) - kd v,     clamped to +-u_limit,
    command = opening - valve_offset       (controller.compensation.valve_offset)

The command goes to the valves as u_P = u, u_N = -u, as the controllers' does. Low gain on
purpose: its crossover (kp times the valve's velocity per volt g, ``HOLD_BANDWIDTH`` = 2 rad/s)
stays two decades below the chambers' air-spring resonance (~160 rad/s, damping ~0.05) and the
valve's 60 Hz, so it cannot excite them, and its authority is clamped (``u_limit``, a fraction
of a volt: a slow motion at most). The gains are set for the flow the controller's model knows
(``controller.model``'s psi polynomials against the default ones, :func:`flow_gain_ratio`):
the twin's 0.1 gives kp = 50 V/m, kd = 2 V s/m; the idealised plant's 1.0 gives a tenth (its
valve moves the piston ten times faster per volt: the twin's gains there oscillate and fault).
No dead-band inverse: near the target the opening stays inside the valve's dead band and the
piston rests on its air spring, instead of chattering across the band.

The supervisor checks every idle cycle as in an experiment (stroke, pressures, speed, jumps,
stale sensors, and the tracking watchdog on y - y_hold); on a fault the loop writes the safe
value (0 V) and the hold does nothing until reset.
"""
from __future__ import annotations

from .controller import _Base

#: m/s per V of opening, no load, with the default flow polynomials (flow_scale 1; the twin's
#: 0.1 gives 0.041 m/s per V: docs/control.md, "Volts to flow")
VALVE_GAIN_REF = 0.41
#: rad/s: kp * g, the position loop's crossover
HOLD_BANDWIDTH = 2.05
#: kd * g (no unit): the velocity feedback that damps the stick-slip the dry friction makes
HOLD_DAMPING = 0.082
#: Pa: where the flow polynomials are compared (near the u = 0 equilibrium, 5.0157 bar)
P_COMPARE = 5.0e5
#: V: the hold's authority (limits.u_max applies too, whichever is smaller)
HOLD_U_LIMIT = 0.5
#: Hz: cut-off of the low-pass filter on the position's finite difference (the velocity)
VELOCITY_CUTOFF_HZ = 20.0


def flow_gain_ratio(model_psi_plus, reference_psi_plus, p: float = P_COMPARE) -> float:
    """How much flow per volt the controller's model has against the default polynomials:
    psi_model(p) / psi_reference(p) (highest power first, p in Pa); 1 where it cannot tell."""
    def poly(c):
        acc = 0.0
        for a in c:
            acc = acc * p + float(a)
        return acc

    ref = poly(reference_psi_plus)
    r = poly(model_psi_plus) / ref if ref != 0.0 else 1.0
    return r if r > 0.0 and r == r else 1.0


def hold_gains(ratio: float) -> tuple[float, float]:
    """(kp in V/m, kd in V s/m) for a valve of ``ratio`` times the reference flow per volt."""
    g = VALVE_GAIN_REF * ratio
    return HOLD_BANDWIDTH / g, HOLD_DAMPING / g


def hold_opening(error: float, velocity: float, kp: float, kd: float, u_limit: float) -> float:
    """The valve opening (V) the hold asks for: -kp error - kd velocity, clamped to +-u_limit."""
    u = -kp * error - kd * velocity
    if u > u_limit:
        return u_limit
    if u < -u_limit:
        return -u_limit
    return u


class HoldController(_Base):
    """The idle segment's controller with ``serve.idle: hold``. ``step`` returns the command
    (V); ``y_ref`` is the held position, ``sigma`` the error from it, ``v_hat`` the filtered
    velocity (what the supervisor checks). ``m_last``: the latest sample (the next experiment
    designs on it)."""

    kind = "hold"

    def __init__(self, *, rate_hz, tf, u_max, valve_offset, flow_ratio, u_limit=HOLD_U_LIMIT):
        """Its own parameters, not the configuration (no design: _Base.__init__ unused):
        ``rate_hz``: ``loop.rate_hz``; ``tf``: ``controller.tf`` (s: the loop's bookkeeping
        reads it); ``u_max``: ``limits.u_max`` (V); ``valve_offset``:
        ``controller.compensation.valve_offset`` (V); ``flow_ratio``: :func:`flow_gain_ratio`
        of the controller's model (the gains follow); ``u_limit``: the hold's own authority
        (V, :data:`HOLD_U_LIMIT`: not a configuration key)."""
        self.period = 1.0 / float(rate_hz)
        self.tf = float(tf)
        self.u_max = float(u_max)
        self._reset_signals()
        self._comp_valve = False    # _Base.applied() reads it (the pure source has no C default)
        self.kp, self.kd = hold_gains(flow_ratio)
        self.u_limit = min(float(u_limit), self.u_max)
        self.offset = float(valve_offset)
        dt = self.period
        tau = 1.0 / (2.0 * 3.141592653589793 * VELOCITY_CUTOFF_HZ)
        self._alpha = dt / (tau + dt)
        self.y_hold = None          # set by the first sample
        self._y_prev = 0.0
        self._t_prev = 0.0
        self.m_last = None

    def step(self, t, m):
        self.m_last = m
        y = m.position
        if self.y_hold is None:
            self.y_hold = y
            self.y_ref = y
            self._y_prev, self._t_prev = y, m.t
        dt = m.t - self._t_prev
        if dt > 0.0:
            self.v_hat += self._alpha * ((y - self._y_prev) / dt - self.v_hat)
            self._y_prev, self._t_prev = y, m.t
        e = y - self.y_hold
        self.y_hat = y
        self.sigma = e
        opening = hold_opening(e, self.v_hat, self.kp, self.kd, self.u_limit)
        u = opening - self.offset
        lim = self.u_max
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        self.u_unsat = self.u = u
        self.opening = opening
        return u

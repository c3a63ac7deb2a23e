"""Safety supervisor: checked every cycle, a fault latches.

Checks (``safety.*``), in the order they are evaluated:

===================  ====================================================================
kind                 condition
===================  ====================================================================
non_finite           NaN/inf in a measured value, an estimate or the computed u
sensor_stale         no new sample (same seq) for ``stale_cycles`` cycles
sensor_stuck         new samples whose position and both pressures are bit-identical to
                     the previous ones for ``stale_cycles`` cycles (real ADCs always
                     show noise; a frozen node repeats itself)
position_jump        |dy| between consecutive samples > v_max*dt + 3 um: faster than the
                     speed limit allows, i.e. a spike or a broken sensor
stroke_limit         |y| > stroke_limit - stroke_margin
speed_limit          |v_hat| > v_max
pressure_limit       p_P or p_N outside [p_min, p_max]
estimator_divergence |Delta_hat| > max_observer_output
saturation_held      |u| at limits.u_max for longer than max_saturated_s
tracking_divergence  the divergence watchdog: the tracking error against the nominal
                     trajectory, e = sigma - sigma*, leaves its envelope (half the room
                     left between the reference and the stroke limit, at least 2 mm), or
                     its peak grows by more than half in each of 3 consecutive 0.5 s
                     windows while above 1 mm (a growing oscillation, caught long before
                     the stroke limit)
===================  ====================================================================

Overrun streaks and bus errors are detected by the loop and the backend and
latched through :meth:`Supervisor.latch` as well. The check itself is plain
float comparisons; a fault's detail dict is built only when one trips.
"""
from __future__ import annotations

import cython

if cython.compiled:  # C's isfinite: no Python call per value
    from cython.cimports.libc.math import isfinite
else:
    from math import isfinite


#: the divergence watchdog (see the table above)
DIVERGENCE_WINDOW_S = 0.5
DIVERGENCE_GROWTH = 1.5
DIVERGENCE_WINDOWS = 3
DIVERGENCE_MIN_PEAK = 1.0e-3     # m: below this an oscillation is tracking noise, not divergence
ENVELOPE_MIN = 2.0e-3            # m


class Supervisor:
    def __init__(self, safety, rate_hz, position_resolution):
        """``safety``: the configuration's ``safety`` section; ``rate_hz``: the loop's rate
        (``loop.rate_hz``); ``position_resolution``: the sensor's quantum, m
        (``sensors.position_resolution``)."""
        s = safety
        self.enabled = s["enabled"]
        self.y_lim = s["stroke_limit"] - s["stroke_margin"]
        self.v_max = s["v_max"]
        self.p_min, self.p_max = s["p_min"], s["p_max"]
        self.stale_cycles = s["stale_cycles"]
        self.max_sat_cycles = max(1, int(round(s["max_saturated_s"] * rate_hz)))
        self.max_obs = s["max_observer_output"]
        self.jump_slack = 3e-6 + position_resolution
        # the watchdog's constants, read per cycle as C fields rather than module globals
        self._window_s, self._growth, self._min_peak, self._envelope_min = (
            DIVERGENCE_WINDOW_S, DIVERGENCE_GROWTH, DIVERGENCE_MIN_PEAK, ENVELOPE_MIN)
        self.fault = None          # (t, kind, detail) of the first fault, latched
        self.faults = []           # every latched fault (the first one decides)
        self.reset()

    def reset(self):
        self._have_seq = False     # a sample seen yet (its seq in _seq)
        self._seq = 0
        self._same_seq = 0
        self._same_val = 0
        self._have_last = False    # the last new sample's (t, y, pP, pN) in _last_*
        self._last_t = self._last_y = self._last_pP = self._last_pN = 0.0
        self._sat = 0
        self._win_end = DIVERGENCE_WINDOW_S
        self._win_peak = 0.0       # peak |sigma - sigma*| in the current window
        self._prev_peak = -1.0     # in the last one (-1: none yet)
        self._growing = 0          # consecutive windows whose peak grew by DIVERGENCE_GROWTH

    @property
    def faulted(self) -> bool:
        return self.fault is not None

    def latch(self, t: float, kind: str, **detail) -> tuple:
        f = (t, kind, detail)
        self.faults.append(f)
        if self.fault is None:
            self.fault = f
        return f

    def check_measurement(self, t, m):
        """Checks that need only the sample: non-finite values, a stale or frozen sensor, an
        impossible jump, the stroke and the pressure limits. The first that fails is latched
        (:meth:`latch`) and returned as its ``(t, kind, detail)`` record; None when all pass
        or the supervisor is disabled (``safety.enabled: false``)."""
        if not self.enabled:
            return None
        y, pP, pN = m.position, m.p_P, m.p_N
        if not (isfinite(y) and isfinite(pP) and isfinite(pN)):
            return self.latch(t, "non_finite", position=y, p_P=pP, p_N=pN)
        if self._have_seq and m.seq == self._seq:
            self._same_seq += 1
            if self._same_seq >= self.stale_cycles:
                return self.latch(t, "sensor_stale", seq=m.seq, cycles=self._same_seq)
            return None
        self._have_seq = True
        self._seq = m.seq
        self._same_seq = 0
        have_last, last_t, last_y, last_pP, last_pN = (self._have_last, self._last_t, self._last_y,
                                                       self._last_pP, self._last_pN)
        self._have_last = True
        self._last_t, self._last_y, self._last_pP, self._last_pN = m.t, y, pP, pN
        if have_last:
            if y == last_y and pP == last_pP and pN == last_pN:
                self._same_val += 1
                if self._same_val >= self.stale_cycles:
                    return self.latch(t, "sensor_stuck", position=y, p_P=pP, p_N=pN, cycles=self._same_val)
            else:
                self._same_val = 0
            dt = m.t - last_t
            if abs(y - last_y) > self.v_max * max(dt, 0.0) + self.jump_slack:
                return self.latch(t, "position_jump", position=y, previous=last_y, dt=dt)
        if abs(y) > self.y_lim:
            return self.latch(t, "stroke_limit", position=y, limit=self.y_lim)
        if not (self.p_min <= pP <= self.p_max and self.p_min <= pN <= self.p_max):
            return self.latch(t, "pressure_limit", p_P=pP, p_N=pN, p_min=self.p_min, p_max=self.p_max)
        return None

    def check_control(self, t, ctl, u):
        """Checks on the controller's estimates and output."""
        if not self.enabled:
            return None
        v = ctl.v_hat
        if not (isfinite(u) and isfinite(v) and isfinite(ctl.sigma_ddot)
                and isfinite(ctl.delta_hat)):
            return self.latch(t, "non_finite", u=u, v_hat=v, sigma_ddot=ctl.sigma_ddot, delta_hat=ctl.delta_hat)
        if abs(v) > self.v_max:
            return self.latch(t, "speed_limit", v_hat=v, limit=self.v_max)
        if abs(ctl.delta_hat) > self.max_obs and ctl.kind == "ismc":
            return self.latch(t, "estimator_divergence", delta_hat=ctl.delta_hat, limit=self.max_obs)
        if ctl.saturated:
            self._sat += 1
            if self._sat >= self.max_sat_cycles:
                return self.latch(t, "saturation_held", u=u, cycles=self._sat)
        else:
            self._sat = 0
        return self._check_divergence(t, ctl)

    def _check_divergence(self, t, ctl):
        """The divergence watchdog on e = sigma - sigma* (see the module table)."""
        e = abs(ctl.sigma - ctl.sigma_star)
        room = self.y_lim - abs(ctl.y_ref)
        envelope = 0.5 * room if 0.5 * room > self._envelope_min else self._envelope_min
        if e > envelope:
            return self.latch(t, "tracking_divergence", error=e, envelope=envelope, y_ref=ctl.y_ref)
        if e > self._win_peak:
            self._win_peak = e
        if t >= self._win_end:
            peak, prev = self._win_peak, self._prev_peak
            if prev >= 0.0 and peak > self._growth * prev and peak > self._min_peak:
                self._growing += 1
                if self._growing >= DIVERGENCE_WINDOWS:
                    return self.latch(t, "tracking_divergence", error=e, peak=peak, previous_peak=prev,
                                      windows=self._growing)
            else:
                self._growing = 0
            self._prev_peak = peak
            self._win_peak = 0.0
            self._win_end = t + self._window_s
        return None

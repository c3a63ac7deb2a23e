"""The calibration's experiment as a controller of the one loop: the staircase, then (with
``--friction``) the friction phase, one command per cycle from the cycle's sample.

The :class:`~epneu_rt.runtime.loop.Runtime` runs it as it runs the daemon's controllers: its
clock (timer, sensor frame, or simulated time with ``--fast``), its Supervisor on every sample
before :meth:`Staircase.step` (non-finite, stale, stuck, jumps, stroke, pressures; always on
here), its recorder (the MCAP log), its fault path (outputs to the safe value in the cycle
that faults). What is the calibration's own: the schedule (which command, for how long), the
samples the fits need (:class:`~.fits.Record`: one per new sample), and its own limits (the
band around the start, the speed over 20 ms, the recentring time, the planned time), which
raise :class:`~epneu_rt.errors.ControllerFault`: the loop latches it as a fault of that kind.

The schedule reads top to bottom as a sequence of holds: each phase is a generator whose
``yield u`` is one cycle's command and gets the next cycle's sample back. A hold ends on a new
sample without commanding it; the next hold goes on in the same cycle with that sample.
"""
from __future__ import annotations

import math
import sys
import threading
from dataclasses import dataclass

from ..control.controller import _Base
from ..errors import ConfigError, ControllerFault
from .fits import Inconclusive, Record, Span


@dataclass
class Plan:
    """The staircase and its safety envelope (CLI options; docs/calibration.md)."""

    amplitude: float = 0.12      # V, the largest |u|
    levels: int = 20             # magnitudes per sign: amplitude * j / levels, j = 1..levels
    hold_s: float = 0.25         # s per level
    settle_s: float = 0.05       # s discarded at the start of each level (valve, delays)
    rest_s: float = 0.3          # s at 0 V first (also a point of the map)
    band_m: float = 0.010        # abort when the carriage is this far from where it started
    recenter_m: float = 0.003    # between levels, drive it back when it is this far
    recenter_max_s: float = 3.0  # a recentring that takes longer aborts
    max_speed: float = 0.1       # m/s, abort above (position differences over 20 ms)
    recentre_u: float = 0.25     # V, the recentring command (at least the amplitude)

    def check(self, cfg) -> None:
        """ConfigError naming the option."""
        u_max = float(cfg["limits"]["u_max"])
        if not (math.isfinite(self.amplitude) and 0.0 < self.amplitude <= min(1.0, u_max)):
            raise ConfigError("--amplitude", f"must be in (0, {min(1.0, u_max):g}] V, got {self.amplitude!r}")
        if not 3 <= self.levels <= 500:
            raise ConfigError("--levels", f"must be 3..500, got {self.levels!r}")
        if not (math.isfinite(self.hold_s) and 2.0 * self.settle_s < self.hold_s <= 10.0):
            raise ConfigError("--hold", f"must be in ({2 * self.settle_s:g}, 10] s, got {self.hold_s!r}")
        stroke = float(cfg["safety"]["stroke_limit"]) - float(cfg["safety"]["stroke_margin"])
        if not (math.isfinite(self.band_m) and 0.0005 <= self.band_m <= min(0.05, stroke)):
            raise ConfigError("--band", f"must be in [0.0005, {min(0.05, stroke):g}] m, got {self.band_m!r}")
        if not (math.isfinite(self.max_speed) and self.max_speed > 0.0):
            raise ConfigError("--max-speed", f"must be > 0 m/s, got {self.max_speed!r}")

    def steps(self) -> list[float]:
        """The commands after the rest at 0 V: +a1, -a1, +a2, -a2, ..."""
        out = []
        for j in range(1, self.levels + 1):
            a = self.amplitude * j / self.levels
            out += [a, -a]
        return out

    def duration(self) -> float:
        """Planned time without recentring, s."""
        return self.rest_s + 2 * self.levels * self.hold_s


FRICTION_DEFAULTS = {"repeats": 2, "preposition_m": 0.003, "settle_s": 0.3, "ramp_opening": 0.03,
                     "ramp_max_s": 6.0, "motion_m": 3e-6, "slide_opening": 0.5, "slide_s": 0.3, "stop_s": 0.3,
                     "min_speed": 0.03}

#: the reasons the schedule ends with by itself (``Staircase.outcome``, the segment's stop reason)
DONE, INCONCLUSIVE = "calibrated", "inconclusive"


class Staircase(_Base):
    """The calibration's controller (module docstring). ``step(t, m)`` returns the cycle's
    command u (u_P = u, u_N = -u; within ``u_max``).

    ``fit_between(record) -> (u_plus, u_minus)``: with ``friction``, the band's edges from the
    staircase's record, for the friction phase (raises :class:`~.fits.Inconclusive`).
    ``fit_in_cycle``: call it inside the cycle (simulated time: the loop waits, no bench time
    passes), else on a worker thread while the loop goes on at 0 V, supervised (real time: the
    loop keeps its period). ``on_end(reason)``: called once when the schedule ends by itself
    (``Runtime.end_segment``); the cycles after it command 0 V.

    Results: ``rec_staircase`` (the staircase's samples and spans), ``rec_friction``, ``rec``
    (the one of the phase that runs or ran last), ``between`` (what
    ``fit_between`` returned), ``inconclusive`` (its exception), ``y0`` (the start),
    ``max_excursion`` (m), ``outcome`` (``calibrated``, ``inconclusive`` or None: not ended
    by itself)."""

    kind = "calibration"

    def __init__(self, plan: Plan, rate_hz: float, u_max: float, *, friction: bool = False,
                 fit_between=None, fit_in_cycle: bool = True, on_end=None):
        # no design, no model: _Base.__init__ unused (as control/hold.py's HoldController)
        self.period = 1.0 / float(rate_hz)
        self.tf = plan.duration()       # the run's figures split at tF; nothing tracks a reference here
        self.u_max = float(u_max)
        self._reset_signals()
        self._comp_valve = False        # _Base.applied() reads it (the pure source has no C default)
        self.plan = plan
        self.friction = dict(FRICTION_DEFAULTS)
        self.with_friction = bool(friction)
        self.fit_between = fit_between
        self.fit_in_cycle = fit_in_cycle
        self.on_end = on_end
        self.rec = self.rec_staircase = Record()   # rec: the phase's that runs
        self.rec_friction = None
        self.between = None
        self.inconclusive = None
        self.outcome = None
        self.y0 = math.nan
        self.max_excursion = 0.0
        self._k = 0                     # cycles so far (the planned time's check)
        self._n_max = 0
        self._last_seq = None
        self._schedule = None

    # --- the loop's interface ------------------------------------------------------------
    def step(self, t, m):
        if self._schedule is None:
            self._schedule = self._experiment(m)
            u = next(self._schedule)
        else:
            u = self._schedule.send(m)
        self._k += 1
        self.u_unsat = self.u = u
        return u

    # --- per sample ----------------------------------------------------------------------
    def _abort(self, kind: str, detail: str):
        raise ControllerFault(kind, detail)

    def _check(self, m) -> None:
        """The calibration's own limits on a new sample (the daemon's supervisor ran first)."""
        y = m.position
        if math.isfinite(self.y0):
            dy = abs(y - self.y0)
            self.max_excursion = max(self.max_excursion, dy)
            if dy > self.plan.band_m:
                self._abort("calibration_band", f"the carriage moved {dy * 1e3:.2f} mm from its start "
                            f"(--band {self.plan.band_m * 1e3:g} mm)")
        r = self.rec
        if len(r.t) >= 20:
            dt = m.t - r.t[-20]
            if dt > 0.0:
                v = (y - r.y[-20]) / dt
                self.v_hat = v          # the supervisor's speed limit (safety.v_max) sees it too
                if abs(v) > self.plan.max_speed:
                    self._abort("speed_limit", f"|v| = {abs(v):.3f} m/s > {self.plan.max_speed:g} m/s")

    def _take(self, m) -> bool:
        """This cycle's sample: the planned time, then (a new sample only) the limits and the
        record. True: a new sample."""
        if self._k > self._n_max:
            self._abort("timeout", f"the experiment ran past {self._n_max * self.period:.1f} s")
        if m.seq == self._last_seq:
            return False
        self._last_seq = m.seq
        self._check(m)
        if not math.isfinite(self.y0):
            self.y0 = self.y_ref = self.y_hat = m.position
        rec = self.rec
        rec.t.append(m.t)
        rec.y.append(m.position)
        rec.p_P.append(m.p_P)
        rec.p_N.append(m.p_N)
        rec.u.append(math.nan)
        return True

    def _command(self, u: float, new: bool) -> float:
        """The cycle's command, within u_max, noted beside the sample just taken."""
        u = max(-self.u_max, min(self.u_max, u))
        if new:
            self.rec.u[-1] = u
        return u

    def _span(self, kind: str, u: float, m, direction: float = 0.0) -> Span:
        u = max(-self.u_max, min(self.u_max, u))
        span = Span(kind, u, len(self.rec.t) - 1, t0=m.t, direction=direction)
        self.rec.spans.append(span)
        return span

    def _begin(self, n_max_s: float) -> None:
        """A phase begins: its planned time (cycles, from the loop's count so far)."""
        self._n_max = self._k + int(n_max_s / self.period)

    # --- the schedule --------------------------------------------------------------------
    def _experiment(self, m):
        m = yield from self._staircase(m)
        outcome = DONE
        if self.with_friction:
            m = yield from self._fit_between(m)
            if self.inconclusive is not None:
                outcome = INCONCLUSIVE
            else:
                yield from self._friction_phase(m, *self.between)
        self.outcome = outcome
        if self.on_end is not None:
            self.on_end(outcome)
        while True:                     # the run ends after this cycle: 0 V until it does
            yield 0.0

    def _staircase(self, m):
        """The rest, the alternating levels, the recentrings. Returns on the new sample after the
        last level (its command not given)."""
        plan, rec = self.plan, self.rec
        queue = [("rest", 0.0)] + [("level", u) for u in plan.steps()]
        seg = None
        u = 0.0
        self._begin(plan.duration() + 2 * plan.levels * plan.recenter_max_s + 5.0)
        while True:
            new = self._take(m)
            if new:
                i = len(rec.t) - 1
                # the schedule: end the span that has run its time, start the next
                if seg is not None:
                    done = False
                    if seg.kind == "recentre":
                        if abs(m.position - self.y0) <= plan.recenter_m / 3.0:
                            done = True
                        elif m.t - seg.t0 > plan.recenter_max_s:
                            self._abort("calibration_recentre", f"the carriage did not come back within "
                                        f"{plan.recenter_max_s:g} s at {seg.u:+.3f} V ({(m.position - self.y0) * 1e3:+.2f} "
                                        "mm from its start)")
                    else:
                        dur = plan.rest_s if seg.kind == "rest" else plan.hold_s
                        done = m.t - seg.t0 >= dur - 1e-9
                    if done:
                        seg.i1 = i
                        seg = None
                if seg is None:
                    if abs(m.position - self.y0) > plan.recenter_m and rec.spans:
                        nxt = ("recentre", -math.copysign(max(plan.recentre_u, plan.amplitude), m.position - self.y0))
                    elif queue:
                        nxt = queue.pop(0)
                    else:
                        rec.u[-1] = 0.0
                        return m
                    seg = self._span(nxt[0], nxt[1], m)
                    u = seg.u
            m = yield self._command(u, new)

    def _fit_between(self, m):
        """The band's edges from the staircase (``fit_between``), in the cycle or on a worker
        thread (class docstring); returns the sample the friction phase starts with."""
        if self.fit_in_cycle:
            try:
                self.between = self.fit_between(self.rec)
            except Inconclusive as exc:
                self.inconclusive = exc
            return m
        box = {}

        def fit():
            try:
                box["edges"] = self.fit_between(self.rec)
            except BaseException as exc:   # noqa: BLE001 - handed to the loop's thread below
                box["error"] = exc

        # the fit holds the GIL between numpy calls: at Python's 5 ms switch interval the loop
        # would wait for it up to 5 ms a wake-up (a streak of ~20 missed cycles measured, which
        # loop.overrun_policy: fault latches); a fifth of a period while it runs
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.2 * self.period))
        worker = threading.Thread(target=fit, name="epneu-calibrate-fit", daemon=True)
        worker.start()
        u = self._command(0.0, True)
        try:
            while worker.is_alive():
                m = yield u
                if m.seq != self._last_seq:     # still watched: the band, the speed (not recorded)
                    self._last_seq = m.seq
                    self._check(m)
        finally:
            sys.setswitchinterval(switch)
        err = box.get("error")
        if isinstance(err, Inconclusive):
            self.inconclusive = err
        elif err is not None:
            raise err                       # a bug: the loop latches internal_error
        else:
            self.between = box["edges"]
        return m

    def _hold(self, m, u: float, until, max_s: float, what: str, taken: bool):
        """Command u until ``until(m)`` is true for a new sample (abort after max_s); returns that
        sample, its command not given. ``taken``: ``m`` is this cycle's sample, taken already
        (the hold before ended on it)."""
        t0 = None
        while True:
            new = True if taken else self._take(m)
            taken = False
            if new:
                t0 = m.t if t0 is None else t0
                if until(m):
                    return m
                if m.t - t0 > max_s:
                    self._abort("calibration_friction", f"{what}: not within {max_s:g} s at {u:+.3f} V "
                                f"({(m.position - self.y0) * 1e3:+.2f} mm from the start)")
            m = yield self._command(u, new)

    def _friction_phase(self, m, u_plus: float, u_minus: float):
        """Breakaway and sliding each way, twice (docs/calibration.md, "Friction"): per direction
        s, the carriage is put 3 mm to the other side and left to stick at the valve's centre;
        then a small opening (30 mV beyond the band's edge) raises the pressure difference slowly
        until the carriage breaks away (span ``breakaway``), then a larger one (0.5 V beyond)
        slides it (``slide``), then the centre (``stop``)."""
        plan = self.plan
        rec = self.rec = self.rec_friction = Record()
        fr = self.friction
        u_null = 0.5 * (u_plus + u_minus)        # the band's centre: the valve closed
        self._begin(60.0)
        self._last_seq = None                     # the sample handed over is the phase's first
        new = self._take(m)
        y0 = self.y0                              # the staircase's start
        m = yield self._command(u_null, new)
        taken = False
        u_rc = min(max(plan.recentre_u, plan.amplitude), self.u_max)
        for _rep in range(fr["repeats"]):
            for s in (1.0, -1.0):
                edge = u_plus if s > 0 else u_minus
                target = y0 - s * fr["preposition_m"]
                d0 = math.copysign(1.0, target - m.position)
                m = yield from self._hold(m, d0 * u_rc, lambda m: (m.position - target) * d0 >= 0.0,
                                          plan.recenter_max_s, "positioning", taken)
                seg = self._span("settle", u_null, m)
                m = yield from self._hold(m, u_null, lambda m: m.t - seg.t0 >= fr["settle_s"], 5.0, "settle", True)
                seg.i1 = len(rec.t) - 1
                y_st = m.position
                if abs(m.position - rec.y[max(seg.i0, seg.i1 - 50)]) > 2e-6:
                    self._abort("calibration_friction", "the carriage does not stick with the valve closed (no "
                                "stiction to measure, or a load moving it): calibrate without --friction")
                seg = self._span("breakaway", edge + s * fr["ramp_opening"], m, s)
                m = yield from self._hold(m, seg.u, lambda m: abs(m.position - y_st) >= fr["motion_m"],
                                          fr["ramp_max_s"], "breakaway", True)
                seg.i1 = len(rec.t)
                seg = self._span("slide", edge + s * fr["slide_opening"], m, s)
                m_now = yield from self._hold(m, seg.u, lambda m: m.t - seg.t0 >= fr["slide_s"]
                                              or abs(m.position - y0) >= 0.7 * plan.band_m, 1.0, "slide", True)
                seg.i1 = len(rec.t)
                # from the slide's start, as the tool has always timed it: the stop span ends on
                # the first sample once the slide ran its slide_s (docs/calibration.md)
                seg = self._span("stop", u_null, m)
                m = yield from self._hold(m_now, u_null, lambda m: m.t - seg.t0 >= fr["stop_s"], 5.0, "stop", True)
                seg.i1 = len(rec.t)
                taken = True
        return m

"""``epneu-calibrate``: the servo-valves' null offset and dead band, measured on the bench.

    epneu-calibrate --config FILE [--config FILE2 ...] [--set key=value ...] --output cal.yaml
                    [--fast] [--friction] [--amplitude V] [--levels N] [--hold S] [--band M]
                    [--max-speed M/S] [--summary FILE.json]

A short open-loop experiment through the HAL (the same backends as ``epneu-run``): an
alternating staircase of small commands u (u_P = u, u_N = -u) around 0 V, +a1, -a1, +a2,
-a2, ... up to ``--amplitude``, each held ``--hold`` s, while the position and both chamber
pressures are recorded and supervised. From each hold it estimates the valve's *opening* in
the controller model's volts (the u that eq. (1), with the configuration's model of the bench
- volumes, area, phi, psi, i.e. ``plant`` with ``controller.model`` - needs to explain the
measured mass flows), then fits the dead-band map

    opening(u) = k+ (u - u+)   for u > u+
                 0             for u- <= u <= u+
                 k- (u - u-)   for u < u-

The plant adds its null offset to the command and the dead band sits around the spool's
zero, so the band [u-, u+] = [-d - offset, d - offset]: offset = -(u+ + u-)/2 and the dead
zone d = (u+ - u-)/2. k+ and k- (ideally 1) check the model's volts-to-flow scale.

Mass flow from the measurements, per chamber (eq. (1), polytropic): d(p V^k) = krT V^(k-1) q dt
with q = phi(p) + psi(p) u_eff in the chamber P (minus in the chamber N): integrated over the
hold, p V^k / (krT) - int V^(k-1) phi dt = const + u_eff int V^(k-1) psi dt, a straight line
in u_eff fitted by least squares over the hold's samples (both chambers, one u_eff). Exact
for the model whether the carriage is stuck or moving (stick-slip included); the friction
does not enter. See docs/calibration.md (experiment, keys, accuracy, safety, the bench).

With ``--friction``, a second phase follows (the load off or constant): per direction, the
carriage left to stick with the valve closed, then a small opening beyond the band's edge
raises the pressure difference slowly until it breaks away (the drive force there is
F_ext + F_s one way, F_ext - F_s the other), then a larger one slides it above three Stribeck
velocities (the force balance M a = S (p_P - p_N) - b_v v - F_ext - F_c), twice each way
(:func:`fit_friction`).

Output: a configuration fragment for ``epneu-run --config bench.yaml --config cal.yaml``::

    controller:
      compensation:
        valve_offset: <V>
        valve_dead_zone: <V>
        coulomb_friction: <N>     # with --friction
        static_friction: <N>      # with --friction

with a comment header (date, configuration, experiment, fit residuals, 2-sigma uncertainty).

Exit codes (as epneu-run): 0 calibration written; 2 bad configuration or option (one line
naming it); 1 the bench could not be opened; 3 the experiment aborted (a limit, a HAL fault,
a stop signal: outputs at the safe value at once) or was inconclusive (nothing written).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import __version__
from . import config as config_mod
from .errors import ConfigError
from .runtime.outputs import check_output, write_replacing
from .session import EXIT_CONFIG, EXIT_ERROR, EXIT_FAULT, EXIT_OK, bench_lock

log = logging.getLogger("epneu_rt.calibrate")



class CalibrationAbort(Exception):
    """The experiment stopped before its end (a limit, a HAL fault, a stop signal)."""

    def __init__(self, kind: str, detail: str, t: float = math.nan):
        self.kind, self.detail, self.t = kind, detail, t
        super().__init__(f"{kind}: {detail}")


class Inconclusive(Exception):
    """The data do not determine the dead band (say why and what to change)."""


# --- the model of the chambers (the controller's, never the simulated plant's effects) ----------
@dataclass(frozen=True)
class ChamberModel:
    """Eq. (1)'s pneumatics with the configuration's model of the bench."""

    V0: float          # m^3, half volume
    S: float           # m^2, piston area
    k: float           # polytropic index
    krT: float         # k r T
    phi: tuple         # kg/s, highest power first
    psi_plus: tuple    # kg/(s V): filling
    psi_minus: tuple   # kg/(s V): exhausting
    M: float = 3.4     # kg, moving mass (the friction phase's force balance)
    bv: float = 50.0   # N s/m, viscous friction

    @classmethod
    def from_config(cls, cfg) -> "ChamberModel":
        p = config_mod.controller_plant(cfg)   # plant + controller.model: what the controller knows
        k = float(p["polytropic"])
        return cls(float(p["half_volume"]), float(p["area"]), k,
                   k * float(p["gas_constant"]) * float(p["temperature"]),
                   tuple(map(float, p["phi"])), tuple(map(float, p["psi_plus"])),
                   tuple(map(float, p["psi_minus"])), float(p["mass"]), float(p["friction"]))


def _cumtrapz(f: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.zeros_like(f)
    out[1:] = np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(t))
    return out


@dataclass
class OpeningEstimate:
    value: float       # V (the model's u), the valve's effective opening over the window
    se: float          # its standard error, V
    rms_pa: float      # residual of the mass-balance fit, Pa
    n: int             # samples used


def _chamber_lines(t, y, p, model: ChamberModel, chamber: int, psi):
    """(z, w) in pressure units for one chamber: z = const + u_eff w (see module doc)."""
    V = model.V0 + chamber * model.S * y
    k = model.k
    Vk1 = V ** (k - 1.0)
    scale = model.krT / float(np.mean(V)) ** k
    z = (p * V ** k / model.krT - _cumtrapz(Vk1 * np.polyval(model.phi, p), t)) * scale
    w = chamber * _cumtrapz(Vk1 * np.polyval(psi, p), t) * scale
    return z, w


def estimate_opening(t, y, p_P, p_N, model: ChamberModel) -> OpeningEstimate:
    """The valve's effective opening u_eff (V, the model's) over one window of samples with a
    constant command: least squares of both chambers' mass balances with one u_eff (own
    intercepts). psi is psi+ for the filling chamber, psi- for the exhausting one, chosen by
    the sign of the result (both psi are positive: the sign of the flow does not depend on it)."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    pP = np.asarray(p_P, float)
    pN = np.asarray(p_N, float)
    n = len(t)
    if n < 10:
        raise Inconclusive(f"a window of {n} samples is too short")
    best = None
    for sign in (1.0, -1.0):
        psi_P, psi_N = (model.psi_plus, model.psi_minus) if sign > 0 else (model.psi_minus, model.psi_plus)
        zP, wP = _chamber_lines(t, y, pP, model, +1, psi_P)
        zN, wN = _chamber_lines(t, y, pN, model, -1, psi_N)
        zs = np.concatenate([zP - zP.mean(), zN - zN.mean()])
        ws = np.concatenate([wP - wP.mean(), wN - wN.mean()])
        sww = float(ws @ ws)
        if not sww > 0.0:
            raise Inconclusive("a window without elapsed time")
        u = float(ws @ zs) / sww
        res = zs - u * ws
        dof = max(1, 2 * n - 3)
        s2 = float(res @ res) / dof
        best = OpeningEstimate(u, math.sqrt(s2 / sww), math.sqrt(s2), n)
        if (u >= 0.0) == (sign > 0):
            break
    return best


# --- the dead-band fit (pure) -------------------------------------------------------------------
@dataclass
class DeadBandFit:
    valve_offset: float      # V
    valve_dead_zone: float   # V
    u_plus: float            # V, upper edge of the band (flow for u above it)
    u_minus: float           # V, lower edge
    k_plus: float            # opening per volt above the band (1: the model's flow scale is right)
    k_minus: float           # below the band
    se_offset: float         # standard errors, V
    se_dead_zone: float
    residual_rms: float      # V, of the openings about the fitted map
    n_points: int
    n_above: int             # points beyond each edge (each line is fitted on these)
    n_below: int

    def as_dict(self) -> dict:
        return asdict(self)


def _side_gain(u, e, edges, side):
    """For each candidate edge: the least-squares reduction of the cost by a line of positive
    slope through (edge, 0) fitted to the points beyond it (side +1: above, -1: below), its
    slope, and how many points are beyond."""
    x = u[None, :] - edges[:, None]                      # (G, N)
    beyond = (x > 0.0) if side > 0 else (x < 0.0)
    xb = np.where(beyond, x, 0.0)
    sxx = np.einsum("gn,gn->g", xb, xb)
    sxe = xb @ e
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(sxx > 0.0, sxe / sxx, 0.0)
        gain = np.where((sxx > 0.0) & (slope > 0.0), sxe * sxe / sxx, -np.inf)
    return gain, np.where(slope > 0.0, slope, 0.0), beyond.sum(axis=1)


def fit_dead_band(u, opening, resolution: float = 2e-6, min_beyond: int = 3) -> DeadBandFit:
    """Fit the piecewise-linear dead-band map (module doc) to points (u, opening) by least squares.

    The cost separates (the points inside the band cost their opening squared, whichever edge),
    so each edge is searched on a grid over the commanded range with the other side's best edge
    below it, then refined on a finer grid to ``resolution`` V. Raises :class:`Inconclusive`
    unless at least ``min_beyond`` points lie beyond each edge with a positive slope."""
    u = np.asarray(u, float)
    e = np.asarray(opening, float)
    if len(u) != len(e) or len(u) < 2 * min_beyond + 1:
        raise Inconclusive(f"{len(u)} points: at least {2 * min_beyond + 1} are needed")
    lo, hi = float(u.min()), float(u.max())
    span = hi - lo
    if not span > 0.0:
        raise Inconclusive("all points at the same command")
    edges = np.linspace(lo, hi, int(min(20001, max(201, span / 1e-4))))
    # coarse: the best pair (u-, u+) with u- <= u+
    for _round in range(3):
        gp, kp, npb = _side_gain(u, e, edges, +1)
        gm, km, nmb = _side_gain(u, e, edges, -1)
        gp = np.where(npb >= min_beyond, gp, -np.inf)
        gm = np.where(nmb >= min_beyond, gm, -np.inf)
        best_m = np.maximum.accumulate(gm)               # best u- at or below each grid point
        arg_m = np.zeros(len(edges), int)
        cur = 0
        for i in range(len(edges)):                      # index of that prefix maximum
            if gm[i] >= gm[cur]:
                cur = i
            arg_m[i] = cur
        total = gp + best_m
        i_p = int(np.argmax(total))
        if not np.isfinite(total[i_p]):
            sides = [name for name, g in (("upper", gp), ("lower", gm)) if not np.isfinite(g).any()]
            raise Inconclusive(
                f"no flow measured on the {' and '.join(sides) or 'upper or lower'} side of the band within "
                f"{lo:+.4f}..{hi:+.4f} V with at least {min_beyond} levels beyond its edge: "
                "raise --amplitude (or check the supply pressure)")
        i_m = int(arg_m[i_p])
        up, um = float(edges[i_p]), float(edges[i_m])
        step = float(edges[1] - edges[0])
        if step <= resolution:
            break
        a, b = min(um, up) - 2 * step, max(um, up) + 2 * step
        edges = np.unique(np.concatenate([np.linspace(up - 2 * step, up + 2 * step, 201),
                                          np.linspace(um - 2 * step, um + 2 * step, 201)]))
        edges = edges[(edges >= max(lo, a)) & (edges <= min(hi, b))]
    k_p, k_m = float(kp[i_p]), float(km[i_m])
    n_above, n_below = int(npb[i_p]), int(nmb[i_m])
    model = np.where(u > up, k_p * (u - up), np.where(u < um, k_m * (u - um), 0.0))
    res = e - model
    n = len(u)
    s2 = float(res @ res) / max(1, n - 4)
    # Gauss-Newton covariance of (k+, u+) and (k-, u-): the two sides do not share a parameter
    se = {}
    for name, mask, k, edge in (("p", u > up, k_p, up), ("m", u < um, k_m, um)):
        x = u[mask] - edge
        J = np.column_stack([x, -k * np.ones_like(x)])
        try:
            cov = s2 * np.linalg.inv(J.T @ J)
            se[name] = math.sqrt(max(0.0, float(cov[1, 1])))
            se_k = math.sqrt(max(0.0, float(cov[0, 0])))
        except np.linalg.LinAlgError:
            se[name] = se_k = math.inf
        if not k > 5.0 * se_k:    # a slope the noise could make: no flow measured on that side
            side = "upper" if name == "p" else "lower"
            raise Inconclusive(f"no significant flow on the {side} side of the band within {lo:+.4f}..{hi:+.4f} V "
                               f"(slope {k:.3g} +- {se_k:.2g}): raise --amplitude (or check the supply pressure)")
    return DeadBandFit(
        valve_offset=-(up + um) / 2.0, valve_dead_zone=max(0.0, (up - um) / 2.0), u_plus=up, u_minus=um,
        k_plus=k_p, k_minus=k_m, se_offset=0.5 * math.hypot(se["p"], se["m"]),
        se_dead_zone=0.5 * math.hypot(se["p"], se["m"]), residual_rms=math.sqrt(float(res @ res) / n),
        n_points=n, n_above=n_above, n_below=n_below)


# --- the experiment -------------------------------------------------------------------------------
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


@dataclass
class Segment:
    kind: str           # rest | level | recentre
    u: float            # V
    i0: int             # first sample index (into the record)
    i1: int = -1        # one past the last
    t0: float = 0.0
    direction: float = 0.0   # friction phase: the way the carriage is driven (+1, -1)


@dataclass
class Record:
    t: list = field(default_factory=list)
    y: list = field(default_factory=list)
    p_P: list = field(default_factory=list)
    p_N: list = field(default_factory=list)
    u: list = field(default_factory=list)
    segments: list = field(default_factory=list)

    def arrays(self):
        return (np.asarray(self.t), np.asarray(self.y), np.asarray(self.p_P), np.asarray(self.p_N))


class Experiment:
    """Drives the staircase on an opened backend, one command per sample, supervising every
    sample; on any limit or HAL error the outputs go to the safe state in that cycle and
    :class:`CalibrationAbort` is raised."""

    def __init__(self, backend, cfg, plan: Plan, stop=None):
        self.hal = backend
        self.cfg = cfg
        self.plan = plan
        self.stop = stop
        from .runtime.supervisor import Supervisor

        # the daemon's per-sample checks with the configuration's safety limits: non-finite,
        # stale, stuck (bit-identical samples), position jump, stroke, pressures; always on here
        self.sup = Supervisor(cfg["safety"], cfg["loop"]["rate_hz"], cfg["sensors"]["position_resolution"])
        self.sup.enabled = True
        self.u_max = float(cfg["limits"]["u_max"])
        lc = cfg["loop"]
        self.dt = 1.0 / float(lc["rate_hz"])
        self.fast = lc["mode"] == "fast"
        self.on_frames = (not self.fast) and lc["trigger"] == "sensor_frame"
        self.trigger_timeout = float(lc["trigger_timeout_s"])
        self.rec = Record()
        self.y0 = math.nan
        self.max_excursion = 0.0
        self.friction = dict(FRICTION_DEFAULTS)

    # --- supervision ---------------------------------------------------------------------
    def _check(self, m) -> None:
        """The calibration's own limits on a new sample (the daemon's supervisor ran first)."""
        y = m.position
        if math.isfinite(self.y0):
            dy = abs(y - self.y0)
            self.max_excursion = max(self.max_excursion, dy)
            if dy > self.plan.band_m:
                raise CalibrationAbort("calibration_band", f"the carriage moved {dy * 1e3:.2f} mm from its start "
                                       f"(--band {self.plan.band_m * 1e3:g} mm)", m.t)
        r = self.rec
        if len(r.t) >= 20:
            dt = m.t - r.t[-20]
            if dt > 0.0 and abs(y - r.y[-20]) / dt > self.plan.max_speed:
                raise CalibrationAbort("speed_limit", f"|v| = {abs(y - r.y[-20]) / dt:.3f} m/s > "
                                       f"{self.plan.max_speed:g} m/s", m.t)

    # --- the loop ------------------------------------------------------------------------
    def run(self, friction_edges: tuple | None = None) -> Record:
        """The staircase; then, given the band's edges (u+, u-), the friction phase instead."""
        from hal import HalError

        hal = self.hal
        try:
            if friction_edges is None:
                return self._run()
            return self._run_friction(*friction_edges)
        except HalError as exc:
            hal.safe_state()
            raise CalibrationAbort(getattr(exc, "kind", "hal"), str(exc)) from None
        except BaseException:
            hal.safe_state()
            raise
        finally:
            hal.safe_state()

    def _begin(self, n_max_s: float) -> None:
        """A phase begins: the loop's clock goes on from the last phase (the bench's time is one)."""
        first = not hasattr(self, "_k")
        if first:
            self._k = 0
            self._t_start = time.monotonic()
            self._last_seq = None
        self._n_max = self._k + int(n_max_s / self.dt)
        if first:
            try:
                self.hal.sync(0.5)
            except NotImplementedError:
                pass

    def _abort(self, kind: str, detail: str, t: float = math.nan):
        self.hal.safe_state()
        raise CalibrationAbort(kind, detail, t)

    def _sample(self):
        """Wait for this cycle, read and supervise the sample; record it if new. Returns
        (measurement, new?). Any limit: outputs safe, CalibrationAbort."""
        hal, rec = self.hal, self.rec
        if self.stop is not None and self.stop.requested:
            self._abort("stop", f"stop requested ({self.stop.reason})", rec.t[-1] if rec.t else math.nan)
        if self._k > self._n_max:
            self._abort("timeout", f"the experiment ran past {self._n_max * self.dt:.1f} s")
        if self.fast:
            now = self._k * self.dt
        elif self.on_frames:
            if not hal.wait_for_sample(self.trigger_timeout):
                self._abort("sensor_stale", f"no sensor frame within {self.trigger_timeout:g} s")
            now = time.monotonic() - self._t_start
        else:
            # the timer, as the daemon's: on the period grid; a late cycle skips the periods it
            # missed rather than running several at once (a sim world would see a period twice)
            late = time.monotonic() - self._t_start - self._k * self.dt
            if late > self.dt:
                self._k += int(late / self.dt)
            left = self._t_start + self._k * self.dt - time.monotonic()
            if left > 0.0:
                time.sleep(left)
            now = self._k * self.dt
        self._now = now
        m = hal.read(now)
        fault = self.sup.check_measurement(m.t, m)
        if fault is not None:
            _t, kind, detail = fault
            self._abort(kind, ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}"
                                        for k, v in detail.items()), m.t)
        if m.seq == self._last_seq:
            return m, False
        self._last_seq = m.seq
        try:
            self._check(m)
        except CalibrationAbort:
            hal.safe_state()
            raise
        if not math.isfinite(self.y0):
            self.y0 = m.position
        rec.t.append(m.t)
        rec.y.append(m.position)
        rec.p_P.append(m.p_P)
        rec.p_N.append(m.p_N)
        rec.u.append(math.nan)
        return m, True

    def _command(self, u: float, new: bool) -> None:
        """Write u for this cycle (u_P = u, u_N = -u; within limits.u_max), noted beside the
        sample just taken."""
        u = max(-self.u_max, min(self.u_max, u))
        if new:
            self.rec.u[-1] = u
        self.hal.write(u, -u, self._now)
        self.hal.after_cycle(self._now)
        self._k += 1

    def _segment(self, kind: str, u: float, m, direction: float = 0.0) -> Segment:
        u = max(-self.u_max, min(self.u_max, u))
        seg = Segment(kind, u, len(self.rec.t) - 1, t0=m.t, direction=direction)
        self.rec.segments.append(seg)
        return seg

    def _run(self) -> Record:
        plan, rec = self.plan, self.rec
        queue = [("rest", 0.0)] + [("level", u) for u in plan.steps()]
        seg = None
        u = 0.0
        self._begin(plan.duration() + 2 * plan.levels * plan.recenter_max_s + 5.0)
        while True:
            m, new = self._sample()
            if new:
                i = len(rec.t) - 1
                # the schedule: end the segment that has run its time, start the next
                if seg is not None:
                    done = False
                    if seg.kind == "recentre":
                        if abs(m.position - self.y0) <= plan.recenter_m / 3.0:
                            done = True
                        elif m.t - seg.t0 > plan.recenter_max_s:
                            self._abort("calibration_recentre", f"the carriage did not come back within "
                                        f"{plan.recenter_max_s:g} s at {seg.u:+.3f} V ({(m.position - self.y0) * 1e3:+.2f} "
                                        "mm from its start)", m.t)
                    else:
                        dur = plan.rest_s if seg.kind == "rest" else plan.hold_s
                        done = m.t - seg.t0 >= dur - 1e-9
                    if done:
                        seg.i1 = i
                        seg = None
                if seg is None:
                    if abs(m.position - self.y0) > plan.recenter_m and rec.segments:
                        nxt = ("recentre", -math.copysign(max(plan.recentre_u, plan.amplitude), m.position - self.y0))
                    elif queue:
                        nxt = queue.pop(0)
                    else:
                        rec.u[-1] = 0.0
                        break
                    seg = self._segment(nxt[0], nxt[1], m)
                    u = seg.u
            self._command(u, new)
        self.hal.safe_state()
        return rec

    # --- friction (opt-in) ---------------------------------------------------------------
    def _hold(self, u: float, until, max_s: float, what: str):
        """Command u until ``until(m)`` is true for a new sample (or raise after max_s)."""
        t0 = None
        while True:
            m, new = self._sample()
            if new:
                t0 = m.t if t0 is None else t0
                if until(m):
                    return m
                if m.t - t0 > max_s:
                    self._abort("calibration_friction", f"{what}: not within {max_s:g} s at {u:+.3f} V "
                                f"({(m.position - self.y0) * 1e3:+.2f} mm from the start)", m.t)
            self._command(u, new)

    def _run_friction(self, u_plus: float, u_minus: float) -> Record:
        """Breakaway and sliding each way, twice (docs/calibration.md, "Friction"): per direction
        s, the carriage is put 3 mm to the other side and left to stick at 0 V; then a small
        opening (30 mV beyond the band's edge) raises the pressure difference slowly until
        the carriage breaks away (segment ``breakaway``), then a larger one (0.25 V beyond)
        slides it (``slide``), then 0 V (``stop``)."""
        plan = self.plan
        rec = self.rec = Record()
        fr = self.friction
        u_null = 0.5 * (u_plus + u_minus)        # the band's centre: the valve closed
        self._begin(60.0)
        m, new = self._sample()
        y0 = self.y0                              # the staircase's start (this sample's if none)
        self._command(u_null, new)
        u_rc = min(max(plan.recentre_u, plan.amplitude), self.u_max)
        for rep in range(fr["repeats"]):
            for s in (1.0, -1.0):
                edge = u_plus if s > 0 else u_minus
                target = y0 - s * fr["preposition_m"]
                d0 = math.copysign(1.0, target - m.position)
                m = self._hold(d0 * u_rc, lambda m: (m.position - target) * d0 >= 0.0, plan.recenter_max_s,
                               "positioning")
                seg = self._segment("settle", u_null, m)
                m = self._hold(u_null, lambda m: m.t - seg.t0 >= fr["settle_s"], 5.0, "settle")
                seg.i1 = len(rec.t) - 1
                y_st = m.position
                if abs(m.position - rec.y[max(seg.i0, seg.i1 - 50)]) > 2e-6:
                    self._abort("calibration_friction", "the carriage does not stick with the valve closed (no stiction to "
                                "measure, or a load moving it): calibrate without --friction", m.t)
                seg = self._segment("breakaway", edge + s * fr["ramp_opening"], m, s)
                m = self._hold(seg.u, lambda m: abs(m.position - y_st) >= fr["motion_m"], fr["ramp_max_s"],
                               "breakaway")
                seg.i1 = len(rec.t)
                seg = self._segment("slide", edge + s * fr["slide_opening"], m, s)
                self._hold(seg.u, lambda m: m.t - seg.t0 >= fr["slide_s"] or abs(m.position - y0) >= 0.7 * plan.band_m,
                           1.0, "slide")
                seg.i1 = len(rec.t)
                seg = self._segment("stop", u_null, m)
                m = self._hold(u_null, lambda m: m.t - seg.t0 >= fr["stop_s"], 5.0, "stop")
                seg.i1 = len(rec.t)
        m = self._hold(0.0, lambda m: True, 1.0, "end")
        self.hal.safe_state()
        return rec


FRICTION_DEFAULTS = {"repeats": 2, "preposition_m": 0.003, "settle_s": 0.3, "ramp_opening": 0.03,
                     "ramp_max_s": 6.0, "motion_m": 3e-6, "slide_opening": 0.5, "slide_s": 0.3, "stop_s": 0.3,
                     "min_speed": 0.03}


# --- from the record to the fit ------------------------------------------------------------------
@dataclass
class Window:
    kind: str
    u: float
    t0: float
    opening: float
    se: float
    rms_pa: float
    n: int


def windows(rec: Record, model: ChamberModel, settle_s: float, min_s: float = 0.08) -> list[Window]:
    """One opening estimate per segment, its first ``settle_s`` dropped; segments shorter than
    ``min_s`` after that are skipped."""
    t, y, pP, pN = rec.arrays()
    out = []
    for s in rec.segments:
        i1 = s.i1 if s.i1 >= 0 else len(t)
        idx = np.arange(s.i0, i1)
        idx = idx[t[idx] >= s.t0 + settle_s]
        if len(idx) < 10 or t[idx[-1]] - t[idx[0]] < min_s:
            continue
        est = estimate_opening(t[idx], y[idx], pP[idx], pN[idx], model)
        out.append(Window(s.kind, s.u, s.t0, est.value, est.se, est.rms_pa, est.n))
    return out


@dataclass
class FrictionFit:
    static_friction: float     # N, breakaway: half the difference of the two directions' drive forces
    coulomb_friction: float    # N, sliding above min_speed
    external_force: float      # N, the load the two directions agree on (0 with the load off)
    breakaway: list            # N, S (p_P - p_N) at each breakaway, in order (+, -, +, -, ...)
    sliding: list              # N, median friction per slide (signed)
    se_static: float           # N, standard errors from the repeats' spread
    se_coulomb: float
    n_sliding: int             # samples above min_speed

    def as_dict(self) -> dict:
        return asdict(self)


def fit_friction(rec: Record, model: ChamberModel, min_speed: float = 0.03, window: int = 21) -> FrictionFit:
    """Friction from the friction phase's record (:meth:`Experiment.run` with the band's edges).

    Breakaway: the drive force S (p_P - p_N) when the carriage broke away (a line fitted over
    the 60 ms before the first sample 3 um away, taken at that sample, less the force it rose
    by while the carriage covered those 3 um from rest: see the code); in one direction it is
    F_ext + F_s, in the other F_ext - F_s. Sliding: M a = S (p_P - p_N) - b_v v - F_ext - F_f
    with v and a from the position (Savitzky-Golay, ``window`` samples, cubic), the friction's
    median over the samples above ``min_speed`` (where the Stribeck peak has decayed) each way."""
    from scipy.signal import savgol_filter

    t, y, pP, pN = rec.arrays()
    D = model.S * (pP - pN)
    dt = float(np.median(np.diff(t)))
    brk, slides = [], []
    for seg in rec.segments:
        if seg.kind == "breakaway":
            i_on = seg.i1 - 1
            lo = max(seg.i0, i_on - 60)
            if i_on - 2 - lo < 10:
                raise Inconclusive("a breakaway came too soon after the ramp began")
            c = np.polyfit(t[lo:i_on - 1] - t[i_on], D[lo:i_on - 1], 1)
            # the carriage was seen to move only once it had gone dy: from rest with the drive
            # exceeding the friction by rate * tau, y = rate tau^3 / (6 M), so it broke away
            # tau = (6 M dy / rate)^(1/3) earlier, at a drive force rate * tau lower
            rate = abs(float(c[0]))
            dy = abs(y[i_on] - y[seg.i0])
            tau = (6.0 * model.M * dy / rate) ** (1.0 / 3.0) if rate > 0.0 else 0.0
            brk.append((seg.direction, float(c[1]) - math.copysign(rate * tau, seg.direction)))
    dplus = [f for s, f in brk if s > 0]
    dminus = [f for s, f in brk if s < 0]
    n = min(len(dplus), len(dminus))
    if n < 1:
        raise Inconclusive("no breakaway recorded each way")
    pairs_s = [(a - b) / 2.0 for a, b in zip(dplus[:n], dminus[:n])]
    pairs_e = [(a + b) / 2.0 for a, b in zip(dplus[:n], dminus[:n])]
    f_s, f_ext = float(np.mean(pairs_s)), float(np.mean(pairs_e))
    if not f_s > 0.0 or any(b - f_ext <= 0.0 for b in dplus) or any(b - f_ext >= 0.0 for b in dminus):
        raise Inconclusive(f"breakaway drive forces {', '.join(f'{f:+.1f}' for _s, f in brk)} N do not bracket a "
                           "constant load: the load must be off or constant during the friction phase")
    tol = max(5.0, 0.1 * f_s)
    if max(pairs_e) - min(pairs_e) > tol or max(pairs_s) - min(pairs_s) > tol:
        raise Inconclusive(f"the repeats disagree (breakaway drive forces {', '.join(f'{f:+.1f}' for _s, f in brk)} N,"
                           f" more than {tol:.1f} N apart): a load that changes, or no repeatable breakaway")
    v = savgol_filter(y, window, 3, deriv=1, delta=dt)
    a = savgol_filter(y, window, 3, deriv=2, delta=dt)
    Ds = savgol_filter(D, window, 3)
    F = Ds - model.bv * v - model.M * a - f_ext
    per = {1.0: [], -1.0: []}
    n_sl = 0
    for seg in rec.segments:
        if seg.kind != "slide":
            continue
        s = seg.direction
        idx = np.arange(seg.i0, seg.i1)
        idx = idx[s * v[idx] >= min_speed]
        if len(idx) < 10:
            raise Inconclusive(f"a slide stayed below {min_speed:g} m/s")
        med = float(np.median(F[idx]))
        slides.append(med)
        per[s].append(s * med)
        n_sl += len(idx)
    if not per[1.0] or not per[-1.0]:
        raise Inconclusive("no slide each way")
    f_c = 0.5 * (float(np.mean(per[1.0])) + float(np.mean(per[-1.0])))
    every = per[1.0] + per[-1.0]
    if max(every) - min(every) > tol or not 0.0 <= f_c <= 1.1 * f_s + 2.0:
        raise Inconclusive(f"sliding friction {', '.join(f'{x:+.1f}' for x in slides)} N is not one Coulomb level "
                           f"below the breakaway {f_s:.1f} N: a load that changes, or a slide too short")
    spread_s = float(np.std(pairs_s, ddof=1)) / math.sqrt(n) if n > 1 else math.nan
    cs = [0.5 * (a_ + b_) for a_, b_ in zip(per[1.0], per[-1.0])]
    spread_c = float(np.std(cs, ddof=1)) / math.sqrt(len(cs)) if len(cs) > 1 else math.nan
    return FrictionFit(static_friction=f_s, coulomb_friction=f_c, external_force=f_ext,
                       breakaway=[f for _s, f in brk], sliding=slides, se_static=spread_s,
                       se_coulomb=spread_c, n_sliding=n_sl)


def calibrate(rec: Record, model: ChamberModel, plan: Plan) -> tuple[DeadBandFit, list[Window]]:
    ws = windows(rec, model, plan.settle_s)
    fit = fit_dead_band([w.u for w in ws], [w.opening for w in ws])
    return fit, ws


def fragment(fit: DeadBandFit, friction: FrictionFit | None = None) -> dict:
    """The configuration fragment (the keys of docs/calibration.md)."""
    comp = {"valve_offset": round(fit.valve_offset, 6), "valve_dead_zone": round(fit.valve_dead_zone, 6)}
    if friction is not None:
        comp["coulomb_friction"] = round(max(0.0, friction.coulomb_friction), 2)
        comp["static_friction"] = round(max(0.0, friction.static_friction), 2)
    return {"controller": {"compensation": comp}}


def render(fit: DeadBandFit, ws: list[Window], info: dict, friction: FrictionFit | None = None) -> str:
    """The YAML file: comment header, then the fragment."""
    import yaml

    def mv(v):
        return f"{v * 1e3:+.2f} mV"

    lines = [
        f"# epneu-calibrate {info['version']}, {info['date']}: valve null offset and dead band"
        + (", friction" if friction is not None else ""),
        f"# configuration: {info['config']}" + (f"; --set {' '.join(info['sets'])}" if info["sets"] else ""),
        f"# bench: {info['backend']} ({info['mode']}); experiment {info['duration_s']:.2f} s, "
        f"{len(ws)} windows, |u| <= {info['amplitude']:g} V, the carriage within "
        f"{info['max_excursion_m'] * 1e3:.2f} mm of its start, {info['recentres']} recentring(s)",
        f"# band edges: u+ = {mv(fit.u_plus)}, u- = {mv(fit.u_minus)} (flow for u outside); "
        f"opening per volt beyond them {fit.k_plus:.3f} / {fit.k_minus:.3f} of the model's "
        "(1 = the configuration's volts-to-flow scale is right)",
        f"# fit: {fit.n_points} points ({fit.n_above} above, {fit.n_below} below the band), residual rms "
        f"{fit.residual_rms * 1e3:.3f} mV of opening; 2-sigma: offset +-{2e3 * fit.se_offset:.2f} mV, "
        f"dead zone +-{2e3 * fit.se_dead_zone:.2f} mV",
        "# merge: epneu-run --config <bench.yaml> --config <this file>  (docs/calibration.md)",
    ]
    if friction is not None:
        f = friction
        lines.insert(-1, f"# friction ({info.get('friction_s', 0.0):.1f} s, two breakaways and two slides each way): breakaway "
                     f"drive forces {', '.join(f'{x:+.1f}' for x in f.breakaway)} N -> static {f.static_friction:.1f} N "
                     f"(+-{2 * f.se_static:.1f}), external force {f.external_force:+.1f} N; sliding above "
                     f"{info.get('friction_min_speed', 0.03):g} m/s ({f.n_sliding} samples) -> Coulomb {f.coulomb_friction:.1f} N "
                     f"(+-{2 * f.se_coulomb:.1f}); stribeck_velocity not identified")
    if not (0.7 <= fit.k_plus <= 1.4 and 0.7 <= fit.k_minus <= 1.4):
        lines.append("# WARNING: the measured flow gain is far from the model's: check plant.valve.flow_scale / "
                     "controller.model.psi_plus, psi_minus before trusting the controller")
    return "\n".join(lines) + "\n" + yaml.safe_dump(fragment(fit, friction), sort_keys=False)


# --- command line --------------------------------------------------------------------------------
def parse_args(argv):
    p = argparse.ArgumentParser(prog="epneu-calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", metavar="FILE",
                   help="YAML configuration; repeatable (later files merge over earlier ones)")
    p.add_argument("--set", action="append", default=[], metavar="dotted.key=value",
                   help="override a configuration key (value parsed as YAML); repeatable")
    p.add_argument("--output", required=True, help="the calibration fragment to write (YAML)")
    p.add_argument("--fast", action="store_true", help="simulated time (sim backend)")
    d = Plan()
    p.add_argument("--amplitude", type=float, default=d.amplitude, help=f"largest |u|, V (default {d.amplitude})")
    p.add_argument("--levels", type=int, default=d.levels, help=f"levels per sign (default {d.levels})")
    p.add_argument("--hold", type=float, default=d.hold_s, help=f"s per level (default {d.hold_s})")
    p.add_argument("--band", type=float, default=d.band_m,
                   help=f"abort when the carriage is this far from its start, m (default {d.band_m})")
    p.add_argument("--max-speed", type=float, default=d.max_speed, help=f"abort above, m/s (default {d.max_speed})")
    p.add_argument("--friction", action="store_true",
                   help="also measure the static (breakaway) and Coulomb friction (about 8 s more; the load "
                        "must be off or constant)")
    p.add_argument("--summary", help="write the windows and the fit as JSON here")
    p.add_argument("--quiet", action="store_true", help="only warnings and the result line")
    p.add_argument("--version", action="version", version=f"epneu-rt {__version__}")
    return p.parse_args(argv)


def main(argv=None) -> int:
    from .runtime.signals import run_entry_point   # the stop handlers first of all

    return run_entry_point(_main, argv)


def _main(argv, stop) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    plan = Plan(amplitude=args.amplitude, levels=args.levels, hold_s=args.hold, band_m=args.band,
                max_speed=args.max_speed)
    sets = [*(["loop.mode=fast"] if args.fast else []), *args.set]
    try:
        cfg = config_mod.load(args.config, sets)
        plan.check(cfg)
        # before anything moves: regular files only (never a device node or a FIFO), writable, room
        out_path = check_output("--output", args.output)
        summary_path = check_output("--summary", args.summary) if args.summary else None
        if summary_path == out_path:
            raise ConfigError("--summary", f"{summary_path} is also --output")
        model = ChamberModel.from_config(cfg)
    except ConfigError as exc:
        print(f"epneu-calibrate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        return _calibrate(cfg, plan, model, args, out_path, summary_path, stop)
    except ConfigError as exc:
        print(f"epneu-calibrate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except Exception as exc:  # noqa: BLE001 - one line to the operator, the traceback to the log
        log.exception("unexpected error")
        print(f"epneu-calibrate: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR


def _calibrate(cfg, plan, model, args, out_path, summary_path, stop) -> int:
    from hal import HalError

    from .assemble import build_backend
    from .runtime.locks import LockHeld

    lock = bench_lock(cfg)
    if lock is not None:
        try:
            lock.acquire()
        except LockHeld as exc:
            print(f"epneu-calibrate: {exc}", file=sys.stderr)
            return EXIT_CONFIG
    try:
        backend = build_backend(cfg)
        try:
            backend.open()
        except HalError as exc:
            print(f"epneu-calibrate: cannot open the bench ({cfg['hal']['backend']}): {exc}", file=sys.stderr)
            return EXIT_ERROR
        log.info("calibration: %d levels per sign up to %g V, %g s each (about %.1f s), band %g mm",
                 plan.levels, plan.amplitude, plan.hold_s, plan.duration(), plan.band_m * 1e3)
        exp = Experiment(backend, cfg, plan, stop=stop)
        wall0 = time.perf_counter()
        ffit = rec_f = None
        try:
            rec = exp.run()
            fit, ws = calibrate(rec, model, plan)
            if args.friction:
                log.info("valve: offset %+.2f mV, dead zone %.2f mV; friction phase", fit.valve_offset * 1e3,
                         fit.valve_dead_zone * 1e3)
                rec_f = exp.run((fit.u_plus, fit.u_minus))
                ffit = fit_friction(rec_f, model, exp.friction["min_speed"])
        except CalibrationAbort as exc:
            print(f"epneu-calibrate: aborted at t = {exc.t:.3f} s: {exc.kind}: {exc.detail}; outputs at the "
                  "safe value, nothing written", file=sys.stderr)
            return EXIT_FAULT
        except Inconclusive as exc:
            print(f"epneu-calibrate: inconclusive: {exc}; outputs at the safe value, nothing written", file=sys.stderr)
            return EXIT_FAULT
        finally:
            backend.close()
        wall = time.perf_counter() - wall0
    finally:
        if lock is not None:
            lock.release()
    info = {
        "version": __version__,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": " + ".join(args.config) if args.config else "(defaults)",
        "sets": list(args.set), "backend": cfg["hal"]["backend"], "mode": cfg["loop"]["mode"],
        "duration_s": rec.t[-1] - rec.t[0] if rec.t else 0.0, "amplitude": plan.amplitude,
        "max_excursion_m": exp.max_excursion,
        "recentres": sum(1 for s in rec.segments if s.kind == "recentre"), "wall_s": wall,
    }
    if rec_f is not None:
        info["friction_s"] = rec_f.t[-1] - rec_f.t[0]
        info["friction_min_speed"] = exp.friction["min_speed"]
    try:
        write_replacing("--output", out_path, render(fit, ws, info, ffit))
        if summary_path:
            write_replacing("--summary", summary_path, json.dumps(
                {"info": info, "plan": asdict(plan), "fit": fit.as_dict(), "windows": [asdict(w) for w in ws],
                 "friction": None if ffit is None else ffit.as_dict()}, indent=1) + "\n")
    except OSError as exc:   # the disk filled during the experiment: one line, the bench is safe already
        print(f"epneu-calibrate: cannot write the result ({exc.strerror or exc}); the fit: valve_offset = "
              f"{fit.valve_offset * 1e3:+.2f} mV, valve_dead_zone = {fit.valve_dead_zone * 1e3:.2f} mV",
              file=sys.stderr)
        return EXIT_ERROR
    print(f"epneu-calibrate: valve_offset = {fit.valve_offset * 1e3:+.2f} mV (+-{2e3 * fit.se_offset:.2f}), "
          f"valve_dead_zone = {fit.valve_dead_zone * 1e3:.2f} mV (+-{2e3 * fit.se_dead_zone:.2f}), "
          f"flow gain {fit.k_plus:.3f}/{fit.k_minus:.3f}, {len(ws)} windows over {info['duration_s']:.1f} s"
          + (f", static friction {ffit.static_friction:.1f} N, Coulomb {ffit.coulomb_friction:.1f} N"
             if ffit is not None else "") + f" -> {out_path}", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())

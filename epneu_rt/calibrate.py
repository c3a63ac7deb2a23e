"""``epneu-calibrate``: the servo-valves' null offset and dead band, measured on the bench.

    epneu-calibrate --config FILE [--config FILE2 ...] [--set key=value ...] --output cal.yaml
                    [--fast] [--amplitude V] [--levels N] [--hold S] [--band M] [--summary FILE.json]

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

Output: a configuration fragment for ``epneu-run --config bench.yaml --config cal.yaml``::

    controller:
      compensation:
        valve_offset: <V>
        valve_dead_zone: <V>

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
import os
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import __version__
from . import config as config_mod
from .errors import ConfigError

log = logging.getLogger("epneu_rt.calibrate")

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_FAULT = 0, 1, 2, 3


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

    @classmethod
    def from_config(cls, cfg) -> "ChamberModel":
        p = config_mod.controller_plant(cfg)   # plant + controller.model: what the controller knows
        k = float(p["polytropic"])
        return cls(float(p["half_volume"]), float(p["area"]), k,
                   k * float(p["gas_constant"]) * float(p["temperature"]),
                   tuple(map(float, p["phi"])), tuple(map(float, p["psi_plus"])),
                   tuple(map(float, p["psi_minus"])))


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
        sf = cfg["safety"]
        self.stroke = float(sf["stroke_limit"]) - float(sf["stroke_margin"])
        self.p_min, self.p_max = float(sf["p_min"]), float(sf["p_max"])
        self.stale_cycles = int(sf["stale_cycles"])
        lc = cfg["loop"]
        self.dt = 1.0 / float(lc["rate_hz"])
        self.fast = lc["mode"] == "fast"
        self.on_frames = (not self.fast) and lc["trigger"] == "sensor_frame"
        self.trigger_timeout = float(lc["trigger_timeout_s"])
        self.rec = Record()
        self.y0 = math.nan
        self.max_excursion = 0.0

    # --- supervision ---------------------------------------------------------------------
    def _check(self, m) -> None:
        y, pP, pN = m.position, m.p_P, m.p_N
        if not (math.isfinite(y) and math.isfinite(pP) and math.isfinite(pN)):
            raise CalibrationAbort("non_finite", f"sample y={y!r} p_P={pP!r} p_N={pN!r}", m.t)
        if abs(y) > self.stroke:
            raise CalibrationAbort("stroke_limit", f"|y| = {abs(y) * 1e3:.2f} mm > {self.stroke * 1e3:.1f} mm", m.t)
        if not (self.p_min <= pP <= self.p_max and self.p_min <= pN <= self.p_max):
            raise CalibrationAbort("pressure_limit", f"p_P = {pP:.0f} Pa, p_N = {pN:.0f} Pa outside "
                                   f"[{self.p_min:.0f}, {self.p_max:.0f}] Pa", m.t)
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
    def run(self) -> Record:
        from hal import HalError

        hal = self.hal
        try:
            return self._run()
        except HalError as exc:
            hal.safe_state()
            raise CalibrationAbort(getattr(exc, "kind", "hal"), str(exc)) from None
        except BaseException:
            hal.safe_state()
            raise
        finally:
            hal.safe_state()

    def _run(self) -> Record:
        hal, plan, rec = self.hal, self.plan, self.rec
        steps = plan.steps()
        queue = [("rest", 0.0)] + [("level", u) for u in steps]
        seg = None
        u = 0.0
        last_seq = None
        same = 0
        k = 0
        t_start = time.monotonic()
        n_max = int((plan.duration() + 2 * plan.levels * plan.recenter_max_s + 5.0) / self.dt)
        try:
            hal.sync(0.5)
        except NotImplementedError:
            pass
        while True:
            if self.stop is not None and self.stop.requested:
                hal.safe_state()
                raise CalibrationAbort("stop", f"stop requested ({self.stop.reason})",
                                       rec.t[-1] if rec.t else math.nan)
            if k > n_max:
                hal.safe_state()
                raise CalibrationAbort("timeout", f"the experiment ran past {n_max * self.dt:.1f} s")
            if self.fast:
                now = k * self.dt
            elif self.on_frames:
                if not hal.wait_for_sample(self.trigger_timeout):
                    hal.safe_state()
                    raise CalibrationAbort("sensor_stale", f"no sensor frame within {self.trigger_timeout:g} s")
                now = time.monotonic() - t_start
            else:
                target = t_start + k * self.dt
                left = target - time.monotonic()
                if left > 0.0:
                    time.sleep(left)
                now = time.monotonic() - t_start
            m = hal.read(now)
            if m.seq == last_seq:
                same += 1
                if same >= self.stale_cycles:
                    hal.safe_state()
                    raise CalibrationAbort("sensor_stale", f"no new sample for {same} cycles", m.t)
            else:
                same = 0
                last_seq = m.seq
                try:
                    self._check(m)
                except CalibrationAbort:
                    hal.safe_state()
                    raise
                if not math.isfinite(self.y0):
                    self.y0 = m.position
                i = len(rec.t)
                # the schedule: end the segment that has run its time, start the next
                if seg is not None:
                    done = False
                    if seg.kind == "recentre":
                        back = abs(m.position - self.y0) <= plan.recenter_m / 3.0
                        if back:
                            done = True
                        elif m.t - seg.t0 > plan.recenter_max_s:
                            hal.safe_state()
                            raise CalibrationAbort("calibration_recentre", f"the carriage did not come back "
                                                   f"within {plan.recenter_max_s:g} s at {seg.u:+.3f} V "
                                                   f"({(m.position - self.y0) * 1e3:+.2f} mm from its start)", m.t)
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
                        break
                    seg = Segment(nxt[0], nxt[1], i, t0=m.t)
                    rec.segments.append(seg)
                    u = seg.u
                rec.t.append(m.t)
                rec.y.append(m.position)
                rec.p_P.append(m.p_P)
                rec.p_N.append(m.p_N)
                rec.u.append(u)
            hal.write(u, -u, now)
            hal.after_cycle(now)
            k += 1
        hal.safe_state()
        return rec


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


def calibrate(rec: Record, model: ChamberModel, plan: Plan) -> tuple[DeadBandFit, list[Window]]:
    ws = windows(rec, model, plan.settle_s)
    fit = fit_dead_band([w.u for w in ws], [w.opening for w in ws])
    return fit, ws


def fragment(fit: DeadBandFit) -> dict:
    """The configuration fragment (the keys of docs/calibration.md)."""
    return {"controller": {"compensation": {"valve_offset": round(fit.valve_offset, 6),
                                            "valve_dead_zone": round(fit.valve_dead_zone, 6)}}}


def render(fit: DeadBandFit, ws: list[Window], info: dict) -> str:
    """The YAML file: comment header, then the fragment."""
    import yaml

    def mv(v):
        return f"{v * 1e3:+.2f} mV"

    lines = [
        f"# epneu-calibrate {info['version']}, {info['date']}: valve null offset and dead band",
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
    if not (0.7 <= fit.k_plus <= 1.4 and 0.7 <= fit.k_minus <= 1.4):
        lines.append("# WARNING: the measured flow gain is far from the model's: check plant.valve.flow_scale / "
                     "controller.model.psi_plus, psi_minus before trusting the controller")
    return "\n".join(lines) + "\n" + yaml.safe_dump(fragment(fit), sort_keys=False)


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
    p.add_argument("--summary", help="write the windows and the fit as JSON here")
    p.add_argument("--quiet", action="store_true", help="only warnings and the result line")
    p.add_argument("--version", action="version", version=f"epneu-rt {__version__}")
    return p.parse_args(argv)


def _check_output(key: str, path: str) -> str:
    if not path or path.endswith(os.sep):
        raise ConfigError(key, f"must name a file, got {path!r}")
    path = os.path.abspath(path)
    if os.path.isdir(path):
        raise ConfigError(key, f"{path} is a directory, not a file")
    folder = os.path.dirname(path)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ConfigError(key, f"cannot create the folder {folder}: {exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK | os.X_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise ConfigError(key, f"cannot write {path} (permission denied or read-only file system)")
    return path


def main(argv=None) -> int:
    from .runtime.signals import StopRequest

    stop = StopRequest().install()
    try:
        return _main(argv, stop)
    finally:
        if argv is None:
            stop.ignore_further()
        else:
            stop.restore()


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
        out_path = _check_output("--output", args.output)
        summary_path = _check_output("--summary", args.summary) if args.summary else None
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
    from .runtime.locks import InstanceLock, LockHeld, bench_lock_path

    lock = None
    if cfg["hal"]["backend"] == "socketcan":
        c = cfg["can"]
        try:
            lock = InstanceLock(bench_lock_path(c["interface"], c["channel"]),
                                f"the bench on {c['interface']} {c['channel']}").acquire()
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
        try:
            rec = exp.run()
        except CalibrationAbort as exc:
            print(f"epneu-calibrate: aborted at t = {exc.t:.3f} s: {exc.kind}: {exc.detail}; outputs at the "
                  "safe value, nothing written", file=sys.stderr)
            return EXIT_FAULT
        finally:
            backend.close()
        wall = time.perf_counter() - wall0
    finally:
        if lock is not None:
            lock.release()
    try:
        fit, ws = calibrate(rec, model, plan)
    except Inconclusive as exc:
        print(f"epneu-calibrate: inconclusive: {exc}; nothing written", file=sys.stderr)
        return EXIT_FAULT
    info = {
        "version": __version__,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": " + ".join(args.config) if args.config else "(defaults)",
        "sets": list(args.set), "backend": cfg["hal"]["backend"], "mode": cfg["loop"]["mode"],
        "duration_s": rec.t[-1] - rec.t[0] if rec.t else 0.0, "amplitude": plan.amplitude,
        "max_excursion_m": exp.max_excursion,
        "recentres": sum(1 for s in rec.segments if s.kind == "recentre"), "wall_s": wall,
    }
    text = render(fit, ws, info)
    tmp = out_path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, out_path)
    if summary_path:
        with open(summary_path, "w", encoding="utf-8") as fh:
            json.dump({"info": info, "plan": asdict(plan), "fit": fit.as_dict(),
                       "windows": [asdict(w) for w in ws]}, fh, indent=1)
            fh.write("\n")
    print(f"epneu-calibrate: valve_offset = {fit.valve_offset * 1e3:+.2f} mV (+-{2e3 * fit.se_offset:.2f}), "
          f"valve_dead_zone = {fit.valve_dead_zone * 1e3:.2f} mV (+-{2e3 * fit.se_dead_zone:.2f}), "
          f"flow gain {fit.k_plus:.3f}/{fit.k_minus:.3f}, {len(ws)} windows over {info['duration_s']:.1f} s "
          f"-> {out_path}", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())

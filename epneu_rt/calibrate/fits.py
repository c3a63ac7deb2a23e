"""Calibration's fits: pure functions from the recorded samples to the valve's null offset and
dead band (:func:`fit_staircase`: one opening per hold, :func:`estimate_opening`, then the
dead-band map, :func:`fit_dead_band`) and to the seals' friction (:func:`fit_friction`).

No loop, no backend, no configuration file: arrays in, dataclasses out (tested alone on
synthetic data, tests/test_calibrate.py). The physics (eq. (1)'s chambers with the
configuration's model of the bench) and the experiment they take their data from are in
the package's docstring (:mod:`epneu_rt.calibrate`) and docs/calibration.md.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np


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
        from .. import config as config_mod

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


# --- what the experiment recorded (the staircase controller fills it, the fits read it) -----------
@dataclass
class Span:
    """One stretch of the experiment at one command: ``kind`` rest | level | recentre (the
    staircase), settle | breakaway | slide | stop (the friction phase)."""

    kind: str
    u: float            # V
    i0: int             # first sample index (into the record)
    i1: int = -1        # one past the last
    t0: float = 0.0
    direction: float = 0.0   # friction phase: the way the carriage is driven (+1, -1)


@dataclass
class Record:
    """The samples the experiment took (one per new sample, the command written beside it)
    and its spans: what the fits read."""

    t: list = field(default_factory=list)
    y: list = field(default_factory=list)
    p_P: list = field(default_factory=list)
    p_N: list = field(default_factory=list)
    u: list = field(default_factory=list)
    spans: list = field(default_factory=list)    # Span, in order

    def arrays(self):
        return (np.asarray(self.t), np.asarray(self.y), np.asarray(self.p_P), np.asarray(self.p_N))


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
    """One opening estimate per span, its first ``settle_s`` dropped; spans shorter than
    ``min_s`` after that are skipped."""
    t, y, pP, pN = rec.arrays()
    out = []
    for s in rec.spans:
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
    n_sliding: int             # samples above slide_speed
    slide_speed: float = 0.0   # m/s, the speed above which the slides' samples were taken

    def as_dict(self) -> dict:
        return asdict(self)


def fit_friction(rec: Record, model: ChamberModel, min_speed: float = 0.03, window: int = 21) -> FrictionFit:
    """Friction from the friction phase's record (the staircase controller's second phase).

    Breakaway: the drive force S (p_P - p_N) when the carriage broke away (a line fitted over
    the 60 ms before the first sample 3 um away, taken at that sample, less the force it rose
    by while the carriage covered those 3 um from rest: see the code); in one direction it is
    F_ext + F_s, in the other F_ext - F_s. Sliding: M a = S (p_P - p_N) - b_v v - F_ext - F_f
    with v and a from the position (Savitzky-Golay, ``window`` samples, cubic), the friction's
    median over the samples above ``min_speed`` (where the Stribeck peak has decayed) each way.

    A loaded bench (a load cylinder on the carriage under its force PID) adds its seals and its
    PID's drag, a force that grows with the speed, so two things change there, and only there:
    a slide that never reaches ``min_speed`` (the drive's 0.5 V cannot push the extra drag that
    fast) is read above 0.8 of the slowest slide's top speed, if that is at least half
    ``min_speed`` (``slide_speed`` says which); and a sliding level above the breakaway is kept
    when the slides agree (the drag at the slide's speed is part of what the controller meets
    there: the same meaning as the main job's 109.9 N over a 104.9 N breakaway; the bound
    1.1 F_s + 2 N that refused it assumed the seals' friction alone)."""
    from scipy.signal import savgol_filter

    t, y, pP, pN = rec.arrays()
    D = model.S * (pP - pN)
    dt = float(np.median(np.diff(t)))
    brk, slides = [], []
    for seg in rec.spans:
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
    slides_idx = [seg for seg in rec.spans if seg.kind == "slide"]
    # each slide's top speed over its 10 fastest samples (not one sample's noise)
    tops = [float(np.sort(seg.direction * v[seg.i0:seg.i1])[-10:].min()) if seg.i1 - seg.i0 >= 10 else 0.0
            for seg in slides_idx]
    speed = min_speed
    if tops and min(tops) < min_speed:
        if min(tops) < 0.5 * min_speed:
            raise Inconclusive(f"a slide stayed below {0.5 * min_speed:g} m/s (top {min(tops):.4f} m/s)")
        speed = 0.8 * min(tops)   # the slowest slide's plateau: a loaded bench's drag held it there
    for seg in slides_idx:
        s = seg.direction
        idx = np.arange(seg.i0, seg.i1)
        idx = idx[s * v[idx] >= speed]
        if len(idx) < 10:
            raise Inconclusive(f"a slide stayed below {speed:g} m/s")
        med = float(np.median(F[idx]))
        slides.append(med)
        per[s].append(s * med)
        n_sl += len(idx)
    if not per[1.0] or not per[-1.0]:
        raise Inconclusive("no slide each way")
    f_c = 0.5 * (float(np.mean(per[1.0])) + float(np.mean(per[-1.0])))
    every = per[1.0] + per[-1.0]
    if max(every) - min(every) > tol or not 0.0 <= f_c:
        raise Inconclusive(f"sliding friction {', '.join(f'{x:+.1f}' for x in slides)} N is not one Coulomb level: "
                           f"a load that changes, or a slide too short")
    spread_s = float(np.std(pairs_s, ddof=1)) / math.sqrt(n) if n > 1 else math.nan
    cs = [0.5 * (a_ + b_) for a_, b_ in zip(per[1.0], per[-1.0])]
    spread_c = float(np.std(cs, ddof=1)) / math.sqrt(len(cs)) if len(cs) > 1 else math.nan
    return FrictionFit(static_friction=f_s, coulomb_friction=f_c, external_force=f_ext,
                       breakaway=[f for _s, f in brk], sliding=slides, se_static=spread_s,
                       se_coulomb=spread_c, n_sliding=n_sl, slide_speed=speed)


def fit_staircase(rec: Record, model: ChamberModel, settle_s: float) -> tuple[DeadBandFit, list[Window]]:
    """The staircase's record -> one opening per hold (its first ``settle_s`` dropped) -> the
    dead-band fit. Raises :class:`Inconclusive`."""
    ws = windows(rec, model, settle_s)
    fit = fit_dead_band([w.u for w in ws], [w.opening for w in ws])
    return fit, ws

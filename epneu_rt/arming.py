"""Arming: refuse a run the bench cannot follow.

Before READY the daemon checks the whole run (:func:`horizon`: the run's duration, or, when
the reference settles into a repeating or constant motion, up to one period of it after tF):

1. the reference itself against the stroke (safety.stroke_limit - stroke_margin) and the
   speed limit (safety.v_max), sampled every loop period; no tF can mend that;
2. the nominal motion predicted from the measured x(0) on the controller's own model of the
   bench (``plant`` + ``controller.model``), no disturbance, exact states, the configured
   controller and tF, run by :func:`epneu_rt.simulate.simulate` (the daemon's own loop) over
   the horizon, against |u| <= limits.u_max, the stroke and the speed limit, and the
   numerically sane range; if it fails, the smallest tF of a scan that would be feasible is
   named.

Both are pure functions of a few inputs, so a process that arms many runs (a sweep's worker)
keeps their results: :func:`predict` by :func:`prediction_key` (exactly what the nominal
simulation reads: the prediction's configuration, its horizon and the initial state), the
reference scan as running maxima per reference and loop period. A hit returns what the
computation would (tests/test_sweep_speed.py). The nominal run is the Runtime's cycle without
what the prediction never reads (:func:`_nominal_run`: read, step, write on the same backend
and controller, made in C by :mod:`epneu_rt.nominal`; no timing, statistics or row sink):
the same numbers as :func:`epneu_rt.simulate.simulate`, which remains the reference
(:func:`predict_by_simulate`).
"""
from __future__ import annotations

import json
import math
from collections import OrderedDict

import numpy as np

from .config import as_dict, controller_plant
from .errors import ArmingError, DesignError
from .runtime.load import load_violations
from .simulate import COLUMNS, simulate

TF_SCAN = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.5, 10.0)


COMPENSATION_OFF = {"valve_offset": 0.0, "valve_dead_zone": 0.0, "coulomb_friction": 0.0, "static_friction": 0.0}


def _prediction_cfg(cfg: dict, tf: float) -> dict:
    """The controller's own model of the bench, not the bench twin: no friction, an ideal valve,
    no delay or sensor offsets, no disturbance, exact states (and so no compensation of the
    valve's offset and dead band nor of friction, ``controller.compensation``: there is none
    to compensate in this model; no load actuator)."""
    from .config import replace as config_replace
    from .sim.effects import OFF_PLANT

    plant = {**controller_plant(cfg), **OFF_PLANT}
    return config_replace(cfg, {"plant": plant, "disturbance": [], "load": {"enabled": False},
                                "sensors": {"ideal": True, "position_offset": 0.0, "pressure_offset": 0.0},
                                "controller": {"tf": tf, "estimator": "exact", "compensation": COMPENSATION_OFF},
                                "sim": {"faults": [], "delay_cycles": {"command": 0, "measurement": 0}}})


def horizon(cfg: dict, tf: float) -> float:
    """How long the prediction runs (s): the run's duration (``loop.duration``), cut short where
    the rest only repeats: one period of a sine reference after tF, 0.5 s after tF (and after
    a smooth step's end) for references that come to rest. ``loop.duration: 0`` (until
    signalled) takes that settled horizon."""
    ref = cfg["reference"]
    if ref["kind"] == "sine" and ref["omega"] > 0.0:
        settled = tf + 2.0 * math.pi / ref["omega"]
    elif ref["kind"] == "smooth_step":
        settled = max(tf, ref["start"] + ref["duration"]) + 0.5
    else:
        settled = tf + 0.5
    duration = cfg["loop"]["duration"]
    return min(duration, settled) if duration > 0.0 else settled


class _ReferencePeaks:
    """Running maxima of |y_ref| and |dy_ref/dt| (and where they are reached) sampled every
    loop period: the scan of :func:`reference_violations`, kept per (reference, period) and
    extended as needed, so a run with a shorter or equal horizon reads its answer off."""

    def __init__(self, section, period: float):
        from .control import reference

        self.ref = reference.from_config(section)
        self.period = period
        self.rows: list[tuple] = []            # rows[k]: the peaks over samples 0..k
        self.state = (0.0, 0.0, 0.0, 0.0)      # (y_max, t_y, v_max, t_v) after the last row

    def upto(self, n: int) -> tuple:
        """(y_max, t_y, v_max, t_v) over the samples k = 0 .. n - 1 (n >= 1)."""
        rows, at, period = self.rows, self.ref.at, self.period
        y_max, t_y, v_max, t_v = self.state
        for k in range(len(rows), n):
            t = k * period
            y, v, _, _ = at(t)
            if abs(y) > y_max:
                y_max, t_y = abs(y), t
            if abs(v) > v_max:
                v_max, t_v = abs(v), t
            rows.append((y_max, t_y, v_max, t_v))
        self.state = rows[-1] if rows else self.state
        return rows[n - 1] if n > 0 else (0.0, 0.0, 0.0, 0.0)


_PEAKS: "OrderedDict[str, _ReferencePeaks]" = OrderedDict()
PEAKS_KEPT = 16          # references whose scans a process keeps (each <= 4 floats a sample)


def _reference_peaks(section, period: float, n: int) -> tuple:
    key = json.dumps([as_dict(section), period], sort_keys=True)
    peaks = _PEAKS.get(key)
    if peaks is None:
        peaks = _PEAKS[key] = _ReferencePeaks(section, period)
        while len(_PEAKS) > PEAKS_KEPT:
            _PEAKS.popitem(last=False)
    else:
        _PEAKS.move_to_end(key)
    return peaks.upto(n)


def reference_violations(cfg: dict, duration: float) -> list[str]:
    """The reference itself against the stroke and the speed limit over ``duration``."""
    from .control import reference

    s = cfg["safety"]
    y_lim = s["stroke_limit"] - s["stroke_margin"]
    period = 1.0 / cfg["loop"]["rate_hz"]
    y_max, t_y, v_max, t_v = _reference_peaks(cfg["reference"], period, int(duration / period) + 1)
    out = []
    if y_max > y_lim:
        out.append(f"the reference reaches |y_ref| = {y_max * 1e3:.1f} mm at t = {t_y:.3f} s "
                   f"> {y_lim * 1e3:.1f} mm (safety.stroke_limit - stroke_margin)")
    if v_max > s["v_max"]:
        out.append(f"the reference moves at |dy_ref/dt| = {v_max:.3g} m/s at t = {t_v:.3f} s "
                   f"> safety.v_max = {s['v_max']:g} m/s")
    return out


def _peaks(tf, duration, rate_hz, y, u, diverged) -> dict:
    v = np.gradient(y, 1.0 / rate_hz) if len(y) > 1 else np.zeros(1)
    return {"tf": tf, "horizon_s": duration, "max_abs_u": float(np.max(np.abs(u))),
            "max_abs_y": float(np.max(np.abs(y))), "max_abs_v": float(np.max(np.abs(v))),
            "diverged": diverged}


def predict_by_simulate(cfg: dict, initial: tuple, tf: float | None = None) -> dict:
    """:func:`predict` through :func:`epneu_rt.simulate.simulate` (every row with the plant's
    state, Python per cycle), uncached: the reference the fast path is tested against."""
    tf = cfg["controller"]["tf"] if tf is None else tf
    c = _prediction_cfg(cfg, tf)
    duration = horizon(cfg, tf)
    res = simulate(c, duration=duration, initial=initial)
    col = res.data
    return _peaks(tf, duration, cfg["loop"]["rate_hz"], col[:, COLUMNS.index("y_true")],
                  col[:, COLUMNS.index("u")], res.diverged)


class _RowsInMemory:
    """The nominal run's recorder: the loop's compiled row sink (a :class:`RingProducer`)
    over a buffer that holds every row, so a cycle costs a few C stores, not a Python call."""

    stop_row = False      # as simulate's MemoryRecorder: no final safe row

    def __init__(self, n_rows: int):
        from .record.fields import FIELD_NAMES
        from .record.producer import RingProducer
        from .record.ring import ring_bytes

        self.nfields = len(FIELD_NAMES)
        self.q = n_rows + 1
        self.buf = bytearray(ring_bytes(self.q, self.nfields))
        self.sink = RingProducer(self.buf, self.q, self.nfields)

    def record_fault(self, t, kind, detail) -> None:
        pass              # a fault shows in the rows (u = 0, the motion) as it does through simulate

    def columns(self, *names) -> list:
        from .record.fields import FIELD_INDEX
        from .record.ring import _SLOTS

        n = int(self.sink.head)
        rows = np.frombuffer(self.buf, dtype="<f8", count=n * self.nfields, offset=_SLOTS)
        rows = rows.reshape(n, self.nfields).copy()
        self.sink.release()
        return [rows[:, FIELD_INDEX[name]] for name in names]


def _nominal_setup(c, duration: float, initial: tuple):
    """The configuration, backend (sim, from ``initial``) and controller of the nominal run,
    as :func:`epneu_rt.simulate.simulate` sets them up: simulated time, no supervisor."""
    from .assemble import build_backend, build_controller

    c = dict(c)
    c["loop"] = dict(c["loop"], mode="fast", duration=duration)
    c["safety"] = dict(c["safety"], enabled=False)
    c["hal"] = dict(c["hal"], backend="sim")
    backend = build_backend(c)
    backend.world.initial = tuple(initial)
    return c, backend, build_controller(c)


def _nominal_run_on_runtime(c, duration: float, initial: tuple) -> tuple:
    """(y_true, u, diverged) of the run :func:`epneu_rt.simulate.simulate` makes of ``c``
    (its set-up, line for line, on the daemon's :class:`Runtime`)."""
    from .runtime import metrics
    from .runtime.loop import Runtime

    c, backend, ctl = _nominal_setup(c, duration, initial)
    n = int(round(duration * c["loop"]["rate_hz"]))
    rec = _RowsInMemory(n)
    runtime = Runtime(c, backend, ctl, recorder=rec)
    runtime.arm()
    try:
        runtime.run()
    finally:
        backend.close()
    y_true, y_ref, u = rec.columns("y_true", "y_ref", "u")
    return y_true, u, metrics.diverged(y_true - y_ref) or len(y_true) < n


def _nominal_run(c, duration: float, initial: tuple) -> tuple:
    """(y_true, u, diverged) of :func:`_nominal_run_on_runtime`, without the Runtime.

    The nominal run has no supervisor, no recorder, no load, no faults and no delay, so each
    of its cycles is the Runtime's ``read -> step -> write -> after_cycle`` on the same
    backend and controller and nothing else (no timing, statistics, flags or row sink: what
    the prediction never reads): :func:`epneu_rt.nominal.run`, compiled. The same
    calls in the same order give the same numbers bit for bit (tests/test_sweep_speed.py,
    against :func:`predict_by_simulate`). Anything the plain cycle does not model (an
    exception from the backend or the controller: the Runtime latches it, outputs safe, and
    goes on) runs the whole prediction on the Runtime instead."""
    from . import nominal
    from .runtime import metrics

    c2, backend, ctl = _nominal_setup(c, duration, initial)
    period = 1.0 / c2["loop"]["rate_hz"]
    n = int(round(duration * c2["loop"]["rate_hz"]))
    y_true, y_ref, u = np.empty(n), np.empty(n), np.empty(n)
    try:
        try:
            backend.open()
            backend.safe_state()
            m0 = backend.read(0.0)
            ctl.arm(0.0, m0)
            nominal.run(backend, ctl, n, period, y_true, y_ref, u)
            backend.safe_state()
        finally:
            backend.close()
    except Exception:       # the Runtime's cycle handles it (a fault, u = 0 from then on)
        return _nominal_run_on_runtime(c, duration, initial)
    return y_true, u, metrics.diverged(y_true - y_ref) or len(y_true) < n


# --- the prediction cache ------------------------------------------------------------------
#: what the nominal run never reads, so not part of the key: the log, the live view, the
#: serving daemon, the CAN bus (the run is the sim backend in memory); loop.mode and
#: loop.duration (set by the run itself: the horizon is in the key); with ideal sensors (the
#: prediction's) the noise, its seed and the quantiser; with friction off (the prediction's)
#: the Stribeck velocity. tests/test_sweep_speed.py changes each of these and gets the same
#: prediction, and changes every other input and misses.
NOT_READ = ("record", "live", "serve", "can", "loop.mode", "loop.duration")
NOT_READ_IDEAL_SENSORS = ("sensors.seed", "sensors.pressure_noise", "sensors.position_resolution")
NOT_READ_NO_FRICTION = ("plant.stribeck_velocity",)
CACHE_KEPT = 256          # predictions a process keeps (a few hundred bytes each, plus the key)
_CACHE: "OrderedDict[str, dict]" = OrderedDict()
cache_stats = {"hits": 0, "misses": 0}


def _drop(data: dict, dotted: str) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        data = data.get(p)
        if not isinstance(data, dict):
            return
    data.pop(last, None)


def prediction_key(c, duration: float, initial: tuple) -> str:
    """The cache key of a prediction: its configuration (:func:`_prediction_cfg`) as plain
    data without what the nominal run never reads (:data:`NOT_READ`), its horizon (s) and its
    initial plant state (y, v, p_P, p_N), as JSON (floats written exactly: repr)."""
    data = as_dict(c)
    drop = list(NOT_READ)
    if data["sensors"]["ideal"] and not data["sensors"]["position_offset"] and not data["sensors"]["pressure_offset"]:
        drop += NOT_READ_IDEAL_SENSORS
    if data["plant"]["coulomb_friction"] == 0.0 and data["plant"]["static_friction"] == 0.0:
        drop += NOT_READ_NO_FRICTION
    for k in drop:
        _drop(data, k)
    return json.dumps([data, float(duration), [float(x) for x in initial]], sort_keys=True)


def clear_cache() -> None:
    _CACHE.clear()
    _PEAKS.clear()
    cache_stats.update(hits=0, misses=0)


def predict(cfg: dict, initial: tuple, tf: float | None = None) -> dict:
    """Predicted peaks of the nominal motion over :func:`horizon`: max |u|, |y|, |v| (v from
    the plant). Kept per :func:`prediction_key`: the same inputs return the same dict (a copy)."""
    tf = cfg["controller"]["tf"] if tf is None else tf
    c = _prediction_cfg(cfg, tf)
    duration = horizon(cfg, tf)
    key = prediction_key(c, duration, initial)
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        cache_stats["hits"] += 1
        return dict(hit)
    cache_stats["misses"] += 1
    y, u, diverged = _nominal_run(c, duration, initial)
    pred = _peaks(tf, duration, cfg["loop"]["rate_hz"], y, u, diverged)
    _CACHE[key] = dict(pred)
    while len(_CACHE) > CACHE_KEPT:
        _CACHE.popitem(last=False)
    return pred


def violations(cfg: dict, pred: dict) -> list[str]:
    s = cfg["safety"]
    y_lim = s["stroke_limit"] - s["stroke_margin"]
    out = []
    if pred["diverged"]:
        out.append("the predicted nominal motion diverges")
    if pred["max_abs_u"] >= cfg["limits"]["u_max"]:
        out.append(f"needs |u| = {pred['max_abs_u']:.3g} V >= limits.u_max = {cfg['limits']['u_max']:g} V")
    if pred["max_abs_y"] > y_lim:
        out.append(f"reaches |y| = {pred['max_abs_y'] * 1e3:.1f} mm > {y_lim * 1e3:.1f} mm")
    if pred["max_abs_v"] > s["v_max"]:
        out.append(f"reaches |v| = {pred['max_abs_v']:.3g} m/s > safety.v_max = {s['v_max']:g} m/s")
    return out


def initial_plant(cfg: dict, x0, p_mean: float) -> tuple:
    """A plant state (y, v, p_P, p_N) consistent with the design's x(0) = [sigma, sigma', sigma''].

    The pressures are split around the measured mean so that the model's
    acceleration (no external force) equals the designed one; taking the
    measured pressures as they are would turn sensor noise into a fictitious
    initial acceleration.
    """
    from .control import reference

    p = controller_plant(cfg)
    yr, ydr, yddr, _ = reference.from_config(cfg["reference"]).at(0.0)
    y0, v0, a0 = x0[0] + yr, x0[1] + ydr, x0[2] + yddr
    dp = (p["mass"] * a0 + p["friction"] * v0) / p["area"]
    return (y0, v0, p_mean + 0.5 * dp, p_mean - 0.5 * dp)


def check_feasible(cfg: dict, initial: tuple) -> dict:
    """Raise ArmingError (one line) if the configured run is infeasible; else return the prediction.

    ``initial``: plant state (y, v, p_P, p_N) to predict from (see :func:`initial_plant`).
    """
    load_bad = load_violations(cfg)     # the load actuator's limits (load.enabled only)
    if load_bad:
        raise ArmingError("refusing to arm: " + "; ".join(load_bad))
    ref_bad = reference_violations(cfg, horizon(cfg, cfg["controller"]["tf"]))
    if ref_bad:
        raise ArmingError("refusing to arm: " + "; ".join(ref_bad) + " (reference.*: no tF can follow it)")
    try:
        pred = predict(cfg, initial)
    except DesignError as exc:
        raise ArmingError(f"cannot arm: {exc}") from None
    bad = violations(cfg, pred)
    if not bad:
        return pred
    feasible = None
    for tf in TF_SCAN:
        if tf <= cfg["controller"]["tf"]:
            continue
        try:
            if not violations(cfg, predict(cfg, initial, tf)):
                feasible = tf
                break
        except DesignError:
            continue
    hint = f"; tF = {feasible:g} s would be feasible" if feasible else "; no tF up to 10 s is feasible from this state"
    raise ArmingError(f"refusing to arm with controller.tf = {cfg['controller']['tf']:g} s: "
                      + "; ".join(bad) + hint)

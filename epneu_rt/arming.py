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
"""
from __future__ import annotations

import math

import numpy as np

from .config import controller_plant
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


def reference_violations(cfg: dict, duration: float) -> list[str]:
    """The reference itself against the stroke and the speed limit over ``duration``."""
    from .control import reference

    s = cfg["safety"]
    y_lim = s["stroke_limit"] - s["stroke_margin"]
    ref = reference.from_config(cfg["reference"])
    period = 1.0 / cfg["loop"]["rate_hz"]
    y_max = v_max = 0.0
    t_y = t_v = 0.0
    for k in range(int(duration / period) + 1):
        t = k * period
        y, v, _, _ = ref.at(t)
        if abs(y) > y_max:
            y_max, t_y = abs(y), t
        if abs(v) > v_max:
            v_max, t_v = abs(v), t
    out = []
    if y_max > y_lim:
        out.append(f"the reference reaches |y_ref| = {y_max * 1e3:.1f} mm at t = {t_y:.3f} s "
                   f"> {y_lim * 1e3:.1f} mm (safety.stroke_limit - stroke_margin)")
    if v_max > s["v_max"]:
        out.append(f"the reference moves at |dy_ref/dt| = {v_max:.3g} m/s at t = {t_v:.3f} s "
                   f"> safety.v_max = {s['v_max']:g} m/s")
    return out


def predict(cfg: dict, initial: tuple, tf: float | None = None) -> dict:
    """Predicted peaks of the nominal motion over :func:`horizon`: max |u|, |y|, |v| (v from
    the plant)."""
    tf = cfg["controller"]["tf"] if tf is None else tf
    c = _prediction_cfg(cfg, tf)
    duration = horizon(cfg, tf)
    res = simulate(c, duration=duration, initial=initial)
    col = res.data
    y = col[:, COLUMNS.index("y_true")]
    v = np.gradient(y, 1.0 / cfg["loop"]["rate_hz"]) if len(y) > 1 else np.zeros(1)
    return {"tf": tf, "horizon_s": duration, "max_abs_u": float(np.max(np.abs(col[:, COLUMNS.index("u")]))),
            "max_abs_y": float(np.max(np.abs(y))), "max_abs_v": float(np.max(np.abs(v))),
            "diverged": res.diverged}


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

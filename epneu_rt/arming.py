"""Arming: refuse a design the bench cannot follow.

Before READY the daemon predicts the nominal motion from the measured x(0):
the controller's own model of the bench (``plant`` + ``controller.model``),
no disturbance, exact states, the configured controller and tF, run through
:func:`epneu_rt.simulate.simulate` for tF + 0.5 s. It refuses to arm if the
prediction breaks |u| <= limits.u_max, the stroke (safety.stroke_limit -
stroke_margin) or the speed limit, or if it leaves the numerically sane range;
it then names the smallest tF of a scan that would be feasible.
"""
from __future__ import annotations

import copy

import numpy as np

from .config import controller_plant
from .errors import ArmingError, DesignError
from .sim.effects import idealised
from .simulate import COLUMNS, simulate

TF_SCAN = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.5, 10.0)


def _prediction_cfg(cfg: dict, tf: float) -> dict:
    # the controller's model, not the bench twin: no friction, ideal valve, no delay or offsets
    c = idealised(copy.deepcopy(cfg))
    c["plant"] = idealised({**c, "plant": controller_plant(cfg)})["plant"]
    c["disturbance"] = []
    c["sensors"] = dict(c["sensors"], ideal=True)
    c["controller"] = dict(c["controller"], tf=tf, estimator="exact")
    c["sim"] = dict(c["sim"], faults=[])
    return c


def predict(cfg: dict, initial: tuple, tf: float | None = None) -> dict:
    """Predicted peaks of the nominal motion: max |u|, |y|, |v| (v from the plant)."""
    tf = cfg["controller"]["tf"] if tf is None else tf
    c = _prediction_cfg(cfg, tf)
    res = simulate(c, duration=tf + 0.5, initial=initial)
    col = res.data
    y = col[:, COLUMNS.index("y_true")]
    v = np.gradient(y, 1.0 / cfg["loop"]["rate_hz"]) if len(y) > 1 else np.zeros(1)
    return {"tf": tf, "max_abs_u": float(np.max(np.abs(col[:, COLUMNS.index("u")]))),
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
    """Raise ArmingError (one line) if the configured design is infeasible; else return the prediction.

    ``initial``: plant state (y, v, p_P, p_N) to predict from (see :func:`initial_plant`).
    """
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

#!/usr/bin/env python3
"""What was tried for the force cascade's recovery after a stall (docs/control.md, "Round 6b:
after a stall"): the 9 stall rows (5 / 10 / 20 ms at 3.0 / 3.6 / 5.5 s, sup |y - y_ref| after
tF, mm) for each variant, the daemon's loop in simulated time through research/stall_trace.py
(the same Runtime, backend and world as `epneu-run --fast`; the variants are study subclasses,
not code of the package).

    .venv/bin/python research/stall_variants.py [NAME ...]      # default: all

Variants (the Kalman's re-synchronisation at the gap, then the loop's answer):

    today          F_hat moved with P's change, v and a held (kalman.py resync)
    F held         F_hat held (controller.cascade.gap_force: hold, the package's option)
    F held v prop  F_hat held, v from the controller's model (eq. (1), BenchModel.derivatives)
                   propagated over the gap from the last sample with the held command, F_hat
                   constant (RK4, 1 ms steps): :func:`propagate`
    F held v disp  F_hat held, v = the measured displacement over the gap / its length
    oracle3        the Kalman's state set to the plant's true one for 3 cycles from the gap
    damped z=Z n=N F held, then for N cycles the loop's gains placed with mode_damping Z
    kd0 n=N        F held, k_d = 0 for N cycles (the air spring's damping alone)
    kp0 n=20, kp/2 n=50  F held, k_p = 0 / halved for N cycles: the step of k_p e at the gap
                   taken out (what a desired motion re-joined at the measured position does first)
    bang U         the true velocity error (plant) driven to 0 at U volts from the gap (not a
                   controller: what an immediate full answer does after the held command)
"""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import stall_trace as st  # noqa: E402
from epneu_rt.control.cascade import cascade_gains  # noqa: E402

ROWS = [(d, a) for d in (0.005, 0.01, 0.02) for a in (3.0, 3.6, 5.5)]


def propagate(model, y, v, p_P, p_N, u, force, duration, h=1e-3):
    """(y, v, p_P, p_N) after ``duration`` s of eq. (1) in the controller's model ``model``
    (:class:`~epneu_rt.control.model.BenchModel`) with the command ``u`` (V) held and the
    external force ``force`` (N) constant: RK4 in steps of at most ``h``."""
    n = max(1, int(round(duration / h)))
    h = duration / n
    for _ in range(n):
        k1 = model.derivatives(y, v, p_P, p_N, u, force)
        k2 = model.derivatives(y + h / 2 * k1[0], v + h / 2 * k1[1], p_P + h / 2 * k1[2], p_N + h / 2 * k1[3], u, force)
        k3 = model.derivatives(y + h / 2 * k2[0], v + h / 2 * k2[1], p_P + h / 2 * k2[2], p_N + h / 2 * k2[3], u, force)
        k4 = model.derivatives(y + h * k3[0], v + h * k3[1], p_P + h * k3[2], p_N + h * k3[3], u, force)
        y += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        p_P += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        p_N += h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
    return y, v, p_P, p_N


_CTL = []       # the run's controller (the estimator variant reads its model and last command)
_PLANT = []     # the run's plant (bang)


class _Runtime(st.Runtime):
    def __init__(self, c, backend, ctl, **kw):
        _CTL[:] = [ctl]
        _PLANT[:] = [backend.world.plant]
        super().__init__(c, backend, ctl, **kw)


st.Runtime = _Runtime


def resync_variant(vmode):
    """An estimator class factory: F_hat held, and v per ``vmode`` (held / prop / disp)."""
    def make(base):
        class K(base):
            last = None

            def step(self, m, dt):
                r = base.step(self, m, dt)
                self.last = (m.t, r[0], r[1], m.p_P, m.p_N, self.force)
                return r

            def resync(self, m, hold_force=False):
                t0, y0, v0, pP0, pN0, F0 = self.last
                if vmode == "prop":
                    ctl = _CTL[0]
                    self._x1 = propagate(ctl.model, y0, v0, pP0, pN0, ctl.u, F0, m.t - t0)[1]
                elif vmode == "disp":
                    self._x1 = (m.position - y0) / (m.t - t0)
                self._x0 = m.position
                self._x2 = self.S * (m.p_P - m.p_N)
                self._x3 = self._x5 = 0.0
        return K
    return make


def gains_after_gap(n, z=None, kd_scale=1.0, kp_scale=1.0):
    """A before_step hook: for n cycles from the gap, the loop's gains placed with mode_damping
    z (None: as configured), k_d and k_p scaled."""
    s = {"left": 0, "g": None}

    def f(ctl, t, m):
        if s["g"] is None and ctl.t_prev is not None:
            s["g"] = (ctl.k_f, ctl.k_p, ctl.k_d)
            c = ctl.cascade
            kf, kp, kd = cascade_gains(c.force_bandwidth_hz, c.position_pole_hz, c.mode_damping if z is None else z,
                                       ctl.mass, ctl.bv, ctl.air_stiffness0, 0.0)[:3]
            s["r"] = (kf, kp * kp_scale, kd * kd_scale)
        if ctl.t_prev is not None and t - ctl.t_prev > ctl._dt_max:
            s["left"] = n
        if s["left"] > 0:
            ctl.k_f, ctl.k_p, ctl.k_d = s["r"]
            s["left"] -= 1
        elif s["g"] is not None:
            ctl.k_f, ctl.k_p, ctl.k_d = s["g"]
    return f


def bang(umax):
    """A before_step hook: from the gap, u = +-umax until the plant's true velocity error
    against the desired motion changes sign (at most 40 cycles)."""
    s = {"on": False, "sign": 0.0, "n": 0}

    def f(ctl, t, m):
        if ctl.t_prev is not None and t - ctl.t_prev > ctl._dt_max:
            s["on"], s["n"] = True, 0
        if not s["on"]:
            return None
        ev = _PLANT[0].v - (ctl.reference.at(t - ctl.t0)[1] + ctl.xs2)
        if s["n"] == 0:
            s["sign"] = -1.0 if ev > 0 else 1.0
        s["n"] += 1
        if ev * -s["sign"] <= 0 or s["n"] > 40:
            s["on"] = False
            return None
        return umax * s["sign"]
    return f


HOLD = ["controller.cascade.gap_force=hold"]
VARIANTS = {
    "today": ([], {}),
    "F held": (HOLD, {}),
    "F held v prop": ([], {"estimator_class": resync_variant("prop")}),
    "F held v disp": ([], {"estimator_class": resync_variant("disp")}),
    "oracle3": ([], {"oracle": 3}),
    "damped z=0.5 n=40": (HOLD, {"before_step": lambda: gains_after_gap(40, 0.5)}),
    "damped z=0.7 n=40": (HOLD, {"before_step": lambda: gains_after_gap(40, 0.7)}),
    "kd0 n=40": (HOLD, {"before_step": lambda: gains_after_gap(40, None, 0.0)}),
    "kp0 n=20": (HOLD, {"before_step": lambda: gains_after_gap(20, None, 1.0, 0.0)}),
    "kp/2 n=50": (HOLD, {"before_step": lambda: gains_after_gap(50, None, 1.0, 0.5)}),
    "bang 5": ([], {"before_step": lambda: bang(5.0)}),
    "bang 10": ([], {"before_step": lambda: bang(10.0)}),
}


def main(argv=None):
    names = (argv if argv is not None else sys.argv[1:]) or list(VARIANTS)
    print("variant              sup after tF mm: 5 ms at 3.0 / 3.6 / 5.5, 10 ms ..., 20 ms ...   worst   (v_hat - v at the gap's end, mm/s)")
    for name in names:
        sets, kw = VARIANTS[name]
        kw = {k: (v() if k == "before_step" else v) for k, v in kw.items()}
        sups, verr = [], []
        for d, a in ROWS:
            L, cols, ctl = st.run(["configs/sim.yaml"], sets, a, d, **kw)
            s = st.summary(L, ctl, a, d)
            sups.append(s["sup_after_tf_mm"])
            verr.append(s["v_err_at_end_mm_s"])
        print(f"{name:20s} " + " ".join(f"{x:.3f}" for x in sups) + f"   {max(sups):.3f}   ("
              + " ".join(f"{x:.0f}" for x in verr) + ")")


if __name__ == "__main__":
    main()

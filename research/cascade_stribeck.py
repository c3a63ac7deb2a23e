#!/usr/bin/env python3
"""The reversal's sawtooth, from the linearised force cascade (docs/control.md, "The Stribeck
drop"): the position error a step of the seals' friction from breakaway F_s to sliding F_c
gives when nothing in the loop knows of it (the loop of ``cascade_gains``: no delay, ideal
spool, the force estimate F_hat frozen: the worst case, and with F_hat following at the
Kalman filter's own rate it is smaller), and the same with the drop fed forward through the
spool + link path's lag (a first-order lag tau_ff standing in for it).

Usage: research/cascade_stribeck.py [--coulomb 59.53] [--static 89.67] [--bandwidth 15]
       [--pole 7] [--damping 0.3] [--air 71.7e3]
Prints the peak error (mm) for each case. numpy/scipy only.
"""
import argparse
import os
import sys

import numpy as np
from scipy import signal

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from epneu_rt.control.cascade import cascade_gains  # noqa: E402

M, BV = 3.4, 50.0


def drop_response(k_f, k_p, k_d, air, dF, tau_ff=None, t_end=0.5):
    """Peak |e| (m) after the net force on the carriage steps by +dF (the friction falling by
    dF), the loop linearised with F_hat frozen: (M s^2 + b s)(s + k_f) e + (K s + k_f M (k_p +
    k_d s)) e = (s + k_f) d. With tau_ff the drop is also fed forward to P_d (-dF through a lag
    1/(tau_ff s + 1) standing in for spool, link and the estimate's velocity lag), so
    d_eff = dF (1 - k_f/((s + k_f)(tau_ff s + 1))) on the mass."""
    den = np.polyadd(np.polymul([M, BV, 0.0], [1.0, k_f]), [air + k_f * M * k_d, k_f * M * k_p])
    num = np.array([1.0, k_f])
    if tau_ff is not None:
        # (s + k_f) - k_f/(tau s + 1)  ->  ((s + k_f)(tau s + 1) - k_f)/(tau s + 1)
        num = np.polyadd(np.polymul([1.0, k_f], [tau_ff, 1.0]), [-k_f])
        den = np.polymul(den, [tau_ff, 1.0])
    t = np.linspace(0.0, t_end, 5001)
    _, e = signal.step(signal.TransferFunction(num, den), T=t)
    return float(np.max(np.abs(e))) * dF


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--coulomb", type=float, default=59.53)
    ap.add_argument("--static", type=float, default=89.67)
    ap.add_argument("--bandwidth", type=float, default=15.0)
    ap.add_argument("--pole", type=float, default=7.0)
    ap.add_argument("--damping", type=float, default=0.3)
    ap.add_argument("--air", type=float, default=71.7e3)
    a = ap.parse_args(argv)
    k_f, k_p, k_d, _ = cascade_gains(a.bandwidth, a.pole, a.damping, M, BV, a.air, 0.0)
    dF = a.static - a.coulomb
    print(f"gains k_f {k_f:.1f} 1/s, k_p {k_p:.0f} 1/s^2, k_d {k_d:.1f} 1/s; drop F_s - F_c = {dF:.2f} N")
    print(f"static stiffness (M k_p + F_hat frozen, the air spring's mode): {dF / (M * k_p) * 1e3:.3f} mm "
          f"at M k_p = {M * k_p:.0f} N/m")
    print(f"drop, nothing knows it (F_hat frozen): peak {drop_response(k_f, k_p, k_d, a.air, dF) * 1e3:.3f} mm")
    for tau in (0.002, 0.005, 0.010, 0.020, 0.050):
        print(f"drop fed forward through a {tau * 1e3:4.0f} ms lag: peak "
              f"{drop_response(k_f, k_p, k_d, a.air, dF, tau) * 1e3:.3f} mm")


if __name__ == "__main__":
    main()

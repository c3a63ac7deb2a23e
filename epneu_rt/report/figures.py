"""The report's four figures (the paper's Figs. 2-4 and |sigma| on a log scale) from an
:class:`~.analysis.Analysis`; matplotlib (pyproject's ``[report]`` extra) is imported here only.
"""
from __future__ import annotations

import os

import numpy as np

from .analysis import Analysis, analyse_log


def make_figures(a: "Analysis", out_dir: str, tf: float | None) -> list[str]:
    """The four figures, from an :class:`Analysis` (see :func:`analyse_log` for a log in memory)."""
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    if not isinstance(a, Analysis):
        a = analyse_log(a)
    os.makedirs(out_dir, exist_ok=True)
    written = []

    def pts(series):
        return a.env[series].points()

    def save(fig, name):
        p = os.path.join(out_dir, name)
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    # Fig. 3 style: position
    fig, ax = plt.subplots(figsize=(8, 4.2))
    y_name = "y" if a.has("y") else "y_true"
    ax.plot(*pts(y_name), "b-", lw=1.2, label=f"{y_name} (measured)" if y_name == "y" else "y_true")
    if y_name == "y" and a.has("y_true"):
        ax.plot(*pts("y_true"), "g:", lw=1.0, label="y_true (simulated plant)")
    ax.plot(*pts("y_ref"), "r--", lw=1.2, label="y_ref")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position y (m)")
    ax.set_title("Position")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save(fig, "position.png")

    # Fig. 4 style: control and pressure
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(*pts("u_P"), "b-", lw=1.0)
    a1.set_ylabel("u_P (V)")
    a1.set_title("Control input and chamber N pressure")
    a1.grid(True, alpha=0.4)
    a2.plot(*pts("p_N_bar"), "b-", lw=1.0)
    a2.set_ylabel("p_N (bar)")
    a2.set_xlabel("time (s)")
    a2.grid(True, alpha=0.4)
    fig.tight_layout()
    save(fig, "control_pressure.png")

    # |sigma| on a log scale
    fig, ax = plt.subplots(figsize=(8, 4.2))
    ts, ss = pts("abs_sigma")
    if np.isfinite(ss).any():
        ax.semilogy(ts, ss, "b-", lw=1.0, label="|sigma|")
    else:
        ax.set_yscale("log")
        ax.text(0.5, 0.5, "no finite nonzero sigma", transform=ax.transAxes, ha="center")
    src = a.e_source
    te, ee = pts("abs_error")
    if src is not None and src != "sigma" and np.isfinite(ee).any():
        ax.semilogy(te, ee, color="0.6", lw=0.8, label=f"|tracking error| ({src.split(' (')[0]})")
    if tf is not None:
        ax.axvline(tf, color="r", ls="--", lw=1.2, label=f"tF = {tf:g} s")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|sigma| (m)")
    ax.set_title("Sliding variable")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save(fig, "sigma_log.png")

    # Fig. 2 style: the perturbation, reference and obtained
    fig, ax = plt.subplots(figsize=(8, 4.2))
    drawn = False
    if a.has("f_ext_ref"):
        ax.plot(*pts("f_ext_ref"), "r--", lw=1.2, label="F_ext,ref (reference sent to the load)")
        drawn = True
    if a.has("f_ext"):
        ax.plot(*pts("f_ext"), "b-", lw=1.0, label="F_ext (obtained: measured, or the sim's true force)")
        drawn = True
    if not drawn:
        ax.text(0.5, 0.5, "no load data in this log (load not commanded nor measured)", transform=ax.transAxes,
                ha="center")
    else:
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("external force (N)")
    ax.set_title("Perturbation")
    ax.grid(True, alpha=0.4)
    fig.tight_layout()
    save(fig, "perturbation.png")
    return written

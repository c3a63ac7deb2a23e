"""``epneu-report RUN.mcap [--out DIR]``: figures and a summary of a recorded run.

Reads the log with :func:`epneu_rt.record.read_cycles` (a truncated log from a killed
writer is fine; a rotated set is read from its first file) and writes into ``DIR`` (default:
``<log folder>/<stem>_report/``):

* ``position.png`` — position y (m) and reference y_ref vs time (s) (the paper's Fig. 3);
  the simulated true position y_true is drawn too when the log has it (NaN on hardware),
  and stands in for y when y is missing;
* ``control_pressure.png`` — u_P (V) vs t on top, p_N (bar, absolute) below (Fig. 4);
* ``sigma_log.png`` — |sigma| (m) on a log scale, with a vertical line at tF
  (``metadata["design"]["tf"]``, else ``metadata["config"]["controller"]["tf"]``);
* ``summary.json`` — the printed summary as JSON.

The summary's figures are computed by :mod:`epneu_rt.runtime.metrics`, as in ``epneu-run``'s own
summary: the tracking error is ``y_true - y_ref`` where ``y_true`` is known (simulation), else
``y - y_ref``; ``|sigma(tF)|`` is the sample nearest tF, the sup/rms are over ``t >= tF``.

Exit status: 0 on success; 2, with one line on stderr, when the file is missing or unreadable.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from .record.fields import FLAG_NAMES, FLAG_SAFE_STOP

EXIT_OK = 0
EXIT_UNREADABLE = 2
MAX_PLOT_POINTS = 20000


def _finite_or_none(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_PLOT_POINTS):
    """Decimate for plotting, keeping each bucket's min and max (peaks survive)."""
    n = len(t)
    if n <= max_points:
        return t, y
    b = max_points // 2
    edges = np.linspace(0, n, b + 1).astype(int)
    tt, yy = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        if hi <= lo:
            continue
        seg = y[lo:hi]
        fin = np.isfinite(seg)
        if not fin.any():
            tt += [t[lo]]
            yy += [np.nan]
            continue
        i, j = np.nanargmin(seg), np.nanargmax(seg)
        for k in sorted((i, j)):
            tt.append(t[lo + k])
            yy.append(seg[k])
    return np.asarray(tt), np.asarray(yy)


def _tf_from(metadata: dict):
    design = metadata.get("design") or {}
    tf = _finite_or_none(design.get("tf")) if isinstance(design, dict) else None
    if tf is not None:
        return tf, "design"
    cfg = metadata.get("config") or {}
    ctl = cfg.get("controller") if isinstance(cfg, dict) else None
    tf = _finite_or_none(ctl.get("tf")) if isinstance(ctl, dict) else None
    return (tf, "config") if tf is not None else (None, None)


def _has(log, name: str) -> bool:
    return name in log.names and bool(np.isfinite(log.column(name)).any())


def tracking_error(log):
    """The tracking error the runtime's summary uses: (y_true where known, else y) - y_ref;
    falls back to the controller's ``sigma`` field. -> (array or None, description)."""
    if all(name in log.names for name in ("y", "y_ref")):
        y = log.column("y")
        if "y_true" in log.names:
            yt = log.column("y_true")
            y = np.where(np.isfinite(yt), yt, y)
            src = "y_true - y_ref (y where y_true is NaN)"
        else:
            src = "y - y_ref"
        return y - log.column("y_ref"), src
    if "sigma" in log.names:
        return log.column("sigma"), "sigma"
    return None, None


def _without_stop_rows(log):
    """The log's control cycles only: the final safe write (FLAG_SAFE_STOP) is no cycle."""
    if not len(log) or "flags" not in log.names:
        return log, 0
    stop = (np.nan_to_num(log.column("flags")).astype(np.int64) & FLAG_SAFE_STOP) != 0
    k = int(np.count_nonzero(stop))
    if not k:
        return log, 0
    import dataclasses
    return dataclasses.replace(log, data=log.data[~stop]), k


def summarize(log) -> dict:
    """The numbers the report prints (JSON-safe)."""
    full = log
    log, stop_rows = _without_stop_rows(log)
    n = len(log)
    t = log.column("t") if n else np.array([])
    tf, tf_source = _tf_from(log.metadata)
    out: dict = {
        "files": list(getattr(log, "files", [])),
        "cycles": n,
        "stop_rows": stop_rows,
        "safe_stop": None,
        "t_start": _finite_or_none(t[0]) if n else None,
        "t_end": _finite_or_none(t[-1]) if n else None,
        "duration_s": _finite_or_none(t[-1] - t[0]) if n > 1 else 0.0,
        "truncated": bool(log.truncated),
        "tf": tf,
        "tf_source": tf_source,
    }
    from .runtime import metrics

    cfg = log.metadata.get("config") if isinstance(log.metadata.get("config"), dict) else {}
    u_max = _finite_or_none((cfg.get("limits") or {}).get("u_max")) or 10.0
    if n and "u" in log.names:
        c = metrics.control(log.column("u"), u_max)
    else:
        c = {"max_abs_u": None, "total_variation_u": None, "saturated_fraction": None}
    out.update({k: _finite_or_none(v) for k, v in c.items()})
    e, e_source = tracking_error(log)
    out["tracking_error_source"] = e_source
    keys = ("sigma_at_tf", "sigma_at_half_tf", "max_abs_sigma_after_tf", "rms_sigma_after_tf", "max_abs_sigma")
    tr = metrics.tracking(t, e, tf) if (n and tf is not None and e is not None) else {}
    out.update({k: _finite_or_none(tr.get(k)) for k in keys})
    if n and "flags" in log.names:
        flags = np.nan_to_num(log.column("flags")).astype(np.int64)
        out["flag_counts"] = {name: int(np.count_nonzero(flags & bit)) for bit, name in FLAG_NAMES.items()}
    out["faults"] = [{"t": _finite_or_none(f.get("t")), "kind": f.get("kind"), "detail": f.get("detail")}
                     for f in log.faults if isinstance(f, dict)]
    if stop_rows and all(k in full.names for k in ("t", "u_P", "u_N")):
        last = full.data[-1]
        if int(np.nan_to_num(last[full.names.index("flags")])) & FLAG_SAFE_STOP:
            out["safe_stop"] = {k: _finite_or_none(last[full.names.index(k)]) for k in ("t", "u_P", "u_N")}
    return out


def _fmt(x, scale=1.0, spec=".4g"):
    return "n/a" if x is None else format(x * scale, spec)


def print_summary(s: dict, path: str, out_dir: str, stream=None) -> None:
    lines = [
        f"epneu-report: {path}",
        f"  {s['cycles']} cycles, duration {_fmt(s['duration_s'], spec='.3f')} s"
        f" (t {_fmt(s['t_start'], spec='.3f')} .. {_fmt(s['t_end'], spec='.3f')} s),"
        f" truncated: {'yes' if s['truncated'] else 'no'}",
        ("  stop: " + ("the last row is the final safe write at t = {t:.3f} s: u_P = {u_P:g} V, u_N = {u_N:g} V"
                       .format(**s["safe_stop"]) if s.get("safe_stop") and None not in s["safe_stop"].values()
                       else "no final safe write in the log (the run or its log did not end cleanly)")),
        f"  control: max |u| = {_fmt(s['max_abs_u'])} V, total variation of u = {_fmt(s['total_variation_u'])} V,"
        f" saturated {_fmt(s['saturated_fraction'], 100, '.3g')} %",
    ]
    if s["tf"] is not None:
        lines.append(f"  tracking: tF = {s['tf']:g} s ({s['tf_source']}), |sigma(tF)| = "
                     f"{_fmt(s['sigma_at_tf'], 1e3)} mm, sup |sigma| after tF = "
                     f"{_fmt(s['max_abs_sigma_after_tf'], 1e3)} mm, rms after tF = "
                     f"{_fmt(s['rms_sigma_after_tf'], 1e3)} mm  [error = {s['tracking_error_source']}]")
    else:
        lines.append("  tracking: tF unknown (no design/config metadata)")
    if s["faults"]:
        kinds = ", ".join(f"{f['kind']}@{_fmt(f['t'], spec='.3f')}s" for f in s["faults"][:10])
        more = f" (+{len(s['faults']) - 10} more)" if len(s["faults"]) > 10 else ""
        lines.append(f"  faults: {len(s['faults'])}: {kinds}{more}")
    else:
        lines.append("  faults: none")
    if s.get("flag_counts"):
        nz = {k: v for k, v in s["flag_counts"].items() if v}
        if nz:
            lines.append("  flagged cycles: " + ", ".join(f"{k} {v}" for k, v in nz.items()))
    lines.append(f"  figures and summary.json in {out_dir}")
    print("\n".join(lines), file=stream or sys.stdout)


def make_figures(log, out_dir: str, tf: float | None) -> list[str]:
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    t = log.column("t") if len(log) else np.array([])
    written = []

    def col(name):
        return log.column(name) if name in log.names else np.full(len(t), np.nan)

    def save(fig, name):
        p = os.path.join(out_dir, name)
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    # Fig. 3 style: position
    fig, ax = plt.subplots(figsize=(8, 4.2))
    y_name = "y" if _has(log, "y") else "y_true"
    ax.plot(*_envelope(t, col(y_name)), "b-", lw=1.2, label=f"{y_name} (measured)" if y_name == "y" else "y_true")
    if y_name == "y" and _has(log, "y_true"):
        ax.plot(*_envelope(t, col("y_true")), "g:", lw=1.0, label="y_true (simulated plant)")
    ax.plot(*_envelope(t, col("y_ref")), "r--", lw=1.2, label="y_ref")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position y (m)")
    ax.set_title("Position")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save(fig, "position.png")

    # Fig. 4 style: control and pressure
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(*_envelope(t, col("u_P")), "b-", lw=1.0)
    a1.set_ylabel("u_P (V)")
    a1.set_title("Control input and chamber N pressure")
    a1.grid(True, alpha=0.4)
    a2.plot(*_envelope(t, col("p_N") / 1e5), "b-", lw=1.0)
    a2.set_ylabel("p_N (bar)")
    a2.set_xlabel("time (s)")
    a2.grid(True, alpha=0.4)
    fig.tight_layout()
    save(fig, "control_pressure.png")

    # |sigma| on a log scale
    fig, ax = plt.subplots(figsize=(8, 4.2))
    s = np.abs(col("sigma"))
    s = np.where(s > 0, s, np.nan)
    ts, ss = _envelope(t, s)
    if np.isfinite(ss).any():
        ax.semilogy(ts, ss, "b-", lw=1.0, label="|sigma|")
    else:
        ax.set_yscale("log")
        ax.text(0.5, 0.5, "no finite nonzero sigma", transform=ax.transAxes, ha="center")
    e, src = tracking_error(log)
    if e is not None and src != "sigma" and np.isfinite(e).any():
        ea = np.abs(e)
        ax.semilogy(*_envelope(t, np.where(ea > 0, ea, np.nan)), color="0.6", lw=0.8,
                    label=f"|tracking error| ({src.split(' (')[0]})")
    if tf is not None:
        ax.axvline(tf, color="r", ls="--", lw=1.2, label=f"tF = {tf:g} s")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|sigma| (m)")
    ax.set_title("Sliding variable")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save(fig, "sigma_log.png")
    return written


def _default_out(path: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    stem = os.path.splitext(os.path.basename(path))[0]
    return os.path.join(folder, f"{stem}_report")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="epneu-report", description="Figures and summary of an epneu-rt MCAP log.")
    ap.add_argument("log", help="RUN.mcap (the first file of a rotated set)")
    ap.add_argument("--out", help="output folder (default: <stem>_report/ next to the log)")
    args = ap.parse_args(argv)
    from .record import read_cycles

    path = args.log
    try:
        log = read_cycles(path)
    except FileNotFoundError:
        print(f"epneu-report: {path}: no such file", file=sys.stderr)
        return EXIT_UNREADABLE
    except (OSError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"epneu-report: cannot read {path}: {msg}", file=sys.stderr)
        return EXIT_UNREADABLE
    out_dir = args.out or _default_out(path)
    s = summarize(log)
    make_figures(log, out_dir, s["tf"])
    with open(os.path.join(out_dir, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump({"log": os.path.abspath(path), **s}, fh, indent=2, default=str)
        fh.write("\n")
    try:
        print_summary(s, path, out_dir)
        sys.stdout.flush()
    except BrokenPipeError:   # `epneu-report RUN.mcap | head`: the reader left, the files are written
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""``epneu-report RUN.mcap [--out DIR]``: figures and a summary of a recorded run.

Streams the log with :func:`epneu_rt.record.open_cycles` (one pass, batch by batch, bounded
memory on any log length; binary and former JSON logs; a truncated log from a killed writer
is fine; a rotated set is read from its first file) and writes into ``DIR`` (default:
``<log folder>/<stem>_report/``):

* ``position.png`` — position y (m) and reference y_ref vs time (s) (the paper's Fig. 3);
  the simulated true position y_true is drawn too when the log has it (NaN on hardware),
  and stands in for y when y is missing;
* ``control_pressure.png`` — u_P (V) vs t on top, p_N (bar, absolute) below (Fig. 4);
* ``sigma_log.png`` — |sigma| (m) on a log scale, with a vertical line at tF
  (``metadata["design"]["tf"]``, else ``metadata["config"]["controller"]["tf"]``);
* ``perturbation.png`` — the perturbation actuator's force reference F_ext,ref and the force
  it obtained F_ext (N) vs t (the paper's Fig. 2), when the log has them (``load.enabled``:
  the reference; the load's measurement, or the simulated true force);
* ``summary.json`` — the printed summary as JSON.

The summary's figures are those of :mod:`epneu_rt.runtime.metrics` (as in ``epneu-run``'s own
summary), accumulated batch by batch (:class:`Analysis`; the same numbers as
``metrics.tracking``/``metrics.control`` on the whole arrays, up to the summation order): the
tracking error is ``y_true - y_ref`` where ``y_true`` is known (simulation), else
``y - y_ref``; ``|sigma(tF)|`` is the sample nearest tF, the sup/rms are over ``t >= tF``.
The figures plot every sample of a log of up to :data:`MAX_PLOT_POINTS` cycles; a longer one
is decimated as it streams by (:class:`Envelope`: each bucket's minimum and maximum, at their
own times, so peaks survive).

Exit status: 0 on success; 2, with one line on stderr, when the file is missing or unreadable.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Sequence

import numpy as np

from .errors import MissingExtra, require_extra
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


class Envelope:
    """Decimation for plotting, in constant memory, as the samples stream by.

    Up to ``max_points`` samples: every one is kept. Beyond: buckets of ``w`` consecutive
    samples (``w`` a power of two, doubled, merging neighbours, whenever there would be more
    than ``max_points // 2`` buckets) each keep their minimum and maximum with their times
    (NaN ignored; an all-NaN bucket gives a gap), so a peak anywhere survives; between
    ``max_points // 4`` and ``max_points // 2`` buckets, at most ``max_points`` points."""

    def __init__(self, max_points: int = MAX_PLOT_POINTS):
        self.max_points = max(8, int(max_points))
        self.max_b = self.max_points // 2
        self.raw: list | None = []
        self.n = 0
        self.w = 0
        self.b: list[tuple] = []          # (t_lo, v_lo, t_hi, v_hi) arrays, in time order
        self.nb = 0
        self.tail = (np.empty(0), np.empty(0))

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        self.n += len(t)
        if self.raw is not None:
            self.raw.append((t, v))
            if self.n <= self.max_points:
                return
            t = np.concatenate([a for a, _ in self.raw])
            v = np.concatenate([b for _, b in self.raw])
            self.raw = None
            self.w = 1
            while len(t) / self.w > self.max_b // 2:
                self.w *= 2
        else:
            t = np.concatenate([self.tail[0], t])
            v = np.concatenate([self.tail[1], v])
        w = self.w
        k = len(t) // w
        if k:
            self.b.append(self._buckets(t[:k * w].reshape(k, w), v[:k * w].reshape(k, w)))
            self.nb += k
            while self.nb > self.max_b:
                self._merge()
        self.tail = (t[k * w:], v[k * w:])

    @staticmethod
    def _buckets(T: np.ndarray, V: np.ndarray) -> tuple:
        nan = np.isnan(V)
        ilo = np.argmin(np.where(nan, np.inf, V), axis=1)
        ihi = np.argmax(np.where(nan, -np.inf, V), axis=1)
        r = np.arange(len(T))
        return T[r, ilo], V[r, ilo], T[r, ihi], V[r, ihi]

    def _merge(self) -> None:
        tl, vl, th, vh = (np.concatenate([b[i] for b in self.b]) for i in range(4))
        m = len(tl) // 2 * 2
        a, b = slice(0, m, 2), slice(1, m, 2)
        lo_first = ~(vl[b] < vl[a]) | np.isnan(vl[b])      # keep a's minimum unless b's is lower
        hi_first = ~(vh[b] > vh[a]) | np.isnan(vh[b])
        nl = (np.where(lo_first, tl[a], tl[b]), np.where(lo_first, vl[a], vl[b]))
        nh = (np.where(hi_first, th[a], th[b]), np.where(hi_first, vh[a], vh[b]))
        # a NaN extreme of bucket a (an all-NaN bucket) gives way to b's
        fix_l = np.isnan(nl[1])
        nl = (np.where(fix_l, tl[b], nl[0]), np.where(fix_l, vl[b], nl[1]))
        fix_h = np.isnan(nh[1])
        nh = (np.where(fix_h, th[b], nh[0]), np.where(fix_h, vh[b], nh[1]))
        parts = [(nl[0], nl[1], nh[0], nh[1])]
        if m < len(tl):                  # an odd last bucket stays as it is
            parts.append((tl[m:], vl[m:], th[m:], vh[m:]))
        self.b = parts
        self.nb = sum(len(p[0]) for p in parts)
        self.w *= 2

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        if self.raw is not None:
            if not self.raw:
                return np.empty(0), np.empty(0)
            return np.concatenate([a for a, _ in self.raw]), np.concatenate([b for _, b in self.raw])
        parts = list(self.b)
        if len(self.tail[0]):
            parts.append(self._buckets(self.tail[0].reshape(1, -1), self.tail[1].reshape(1, -1)))
        tl, vl, th, vh = (np.concatenate([p[i] for p in parts]) for i in range(4))
        first = tl <= th
        t = np.empty(2 * len(tl))
        v = np.empty(2 * len(tl))
        t[0::2] = np.where(first, tl, th)
        v[0::2] = np.where(first, vl, vh)
        t[1::2] = np.where(first, th, tl)
        v[1::2] = np.where(first, vh, vl)
        return t, v


def _tf_from(metadata: dict):
    design = metadata.get("design") or {}
    tf = _finite_or_none(design.get("tf")) if isinstance(design, dict) else None
    if tf is not None:
        return tf, "design"
    cfg = metadata.get("config") or {}
    ctl = cfg.get("controller") if isinstance(cfg, dict) else None
    tf = _finite_or_none(ctl.get("tf")) if isinstance(ctl, dict) else None
    return (tf, "config") if tf is not None else (None, None)


#: the fields the report reads
COLUMNS = ("t", "y", "y_true", "y_ref", "sigma", "u", "u_P", "u_N", "p_N", "flags", "f_ext_ref", "f_ext")
#: the series plotted, each an :class:`Envelope`
SERIES = ("y", "y_true", "y_ref", "u_P", "p_N_bar", "abs_sigma", "abs_error", "f_ext_ref", "f_ext")


class Analysis:
    """The report's numbers and figure series, accumulated batch by batch in constant memory.

    ``names``: the log's fields; ``metadata``: its metadata (tF, u_max). :meth:`add` takes
    float arrays whose columns are :attr:`columns`; :meth:`summary` gives what
    :func:`summarize` did on a whole log."""

    def __init__(self, names: Sequence[str], metadata: dict, max_points: int = MAX_PLOT_POINTS):
        self.names = tuple(names)
        self.metadata = metadata
        self.columns = tuple(c for c in COLUMNS if c in self.names)
        self.ix = {c: i for i, c in enumerate(self.columns)}
        self.tf, self.tf_source = _tf_from(metadata)
        cfg = metadata.get("config") if isinstance(metadata.get("config"), dict) else {}
        self.u_max = _finite_or_none((cfg.get("limits") or {}).get("u_max")) or 10.0
        if all(c in self.names for c in ("y", "y_ref")):
            self.e_source = "y_true - y_ref (y where y_true is NaN)" if "y_true" in self.names else "y - y_ref"
        elif "sigma" in self.names:
            self.e_source = "sigma"
        else:
            self.e_source = None
        self.n = 0
        self.t_first = self.t_second = self.t_last = None
        self.finite = {c: 0 for c in self.columns}
        self.env = {s: Envelope(max_points) for s in SERIES}
        # control (metrics.control)
        self.u_absmax = None
        self.u_tv = 0.0
        self.u_sat = 0
        self.u_prev = None
        # tracking (metrics.tracking)
        self.near = {}                        # target time -> (|t - target|, |e|)
        self.sup_after = None
        self.sq_after = 0.0
        self.n_after = 0
        self.sup_all = None                   # nan-ignoring
        # the perturbation actuator: F_ext - F_ext,ref where both are finite
        self.load_n = 0
        self.load_sq = 0.0
        self.load_sup = 0.0
        self.flags = {bit: 0 for bit in FLAG_NAMES}
        # the final safe write after a stop (FLAG_SAFE_STOP): no control cycle, left out of
        # the numbers and figures; named when it is the log's last row
        self.stop_rows = 0
        self.safe_stop = None

    def col(self, batch, name):
        i = self.ix.get(name)
        return batch[:, i] if i is not None else None

    def add(self, batch: np.ndarray) -> None:
        k = len(batch)
        if not k:
            return
        fl = self.col(batch, "flags")
        if fl is not None:
            stop = (np.nan_to_num(fl).astype(np.int64) & FLAG_SAFE_STOP) != 0
            # the log's last row so far: the final safe write, or not
            self.safe_stop = None
            if stop[-1] and all(c in self.ix for c in ("t", "u_P", "u_N")):
                self.safe_stop = {c: _finite_or_none(batch[-1, self.ix[c]]) for c in ("t", "u_P", "u_N")}
            if stop.any():
                self.stop_rows += int(np.count_nonzero(stop))
                batch = batch[~stop]
                k = len(batch)
                if not k:
                    return
        t = self.col(batch, "t")
        if self.t_first is None:
            self.t_first = float(t[0])
            if k > 1:
                self.t_second = float(t[1])
        elif self.t_second is None:
            self.t_second = float(t[0])
        self.t_last = float(t[-1])
        self.n += k
        for c in self.columns:
            self.finite[c] += int(np.count_nonzero(np.isfinite(batch[:, self.ix[c]])))
        u = self.col(batch, "u")
        if u is not None:
            au = np.abs(u)
            m = float(np.max(au))             # NaN if any: as np.max over the whole log
            if self.u_absmax is None or m != m or (self.u_absmax == self.u_absmax and m > self.u_absmax):
                self.u_absmax = m
            d = np.abs(np.diff(u))
            self.u_tv += float(np.sum(d))
            if self.u_prev is not None:
                self.u_tv += abs(float(u[0]) - self.u_prev)
            self.u_prev = float(u[-1])
            self.u_sat += int(np.count_nonzero(au >= self.u_max * (1 - 1e-12)))
        e = self.error(batch)
        if e is not None:
            ae = np.abs(e)
            if self.tf is not None:
                for target in (self.tf, 0.5 * self.tf):
                    dist = np.abs(t - target)
                    j = int(np.argmin(dist))
                    best = self.near.get(target)
                    if best is None or dist[j] < best[0]:
                        self.near[target] = (float(dist[j]), float(ae[j]))
                after = t >= self.tf - 1e-9
                if after.any():
                    tail = e[after]
                    m = float(np.max(np.abs(tail)))     # NaN propagates, as np.max
                    if self.sup_after is None or m != m or (self.sup_after == self.sup_after and m > self.sup_after):
                        self.sup_after = m
                    self.sq_after += float(np.sum(tail ** 2))
                    self.n_after += int(tail.size)
            if not np.isnan(ae).all():           # np.nanmax: NaN ignored
                m = float(np.nanmax(ae))
                self.sup_all = m if self.sup_all is None else max(self.sup_all, m)
        fl = self.col(batch, "flags")
        if fl is not None:
            f = np.nan_to_num(fl).astype(np.int64)
            for bit in self.flags:
                self.flags[bit] += int(np.count_nonzero(f & bit))
        # figure series
        env = self.env
        fr, fe = self.col(batch, "f_ext_ref"), self.col(batch, "f_ext")
        if fr is not None and fe is not None:
            d = (fe - fr)[np.isfinite(fe) & np.isfinite(fr)]
            if d.size:
                self.load_n += int(d.size)
                self.load_sq += float(np.sum(d * d))
                self.load_sup = max(self.load_sup, float(np.max(np.abs(d))))
        for name, series in (("y", "y"), ("y_true", "y_true"), ("y_ref", "y_ref"), ("u_P", "u_P"),
                             ("f_ext_ref", "f_ext_ref"), ("f_ext", "f_ext")):
            c = self.col(batch, name)
            if c is not None:
                env[series].add(t, c)
        pn = self.col(batch, "p_N")
        if pn is not None:
            env["p_N_bar"].add(t, pn / 1e5)
        sg = self.col(batch, "sigma")
        if sg is not None:
            a = np.abs(sg)
            env["abs_sigma"].add(t, np.where(a > 0, a, np.nan))
        if e is not None and self.e_source != "sigma":
            ae = np.abs(e)
            env["abs_error"].add(t, np.where(ae > 0, ae, np.nan))

    def error(self, batch):
        """The tracking error of a batch (as :func:`tracking_error`)."""
        if self.e_source is None:
            return None
        if self.e_source == "sigma":
            return self.col(batch, "sigma")
        y = self.col(batch, "y")
        yt = self.col(batch, "y_true")
        if yt is not None:
            y = np.where(np.isfinite(yt), yt, y)
        return y - self.col(batch, "y_ref")

    def has(self, name: str) -> bool:
        return self.finite.get(name, 0) > 0

    def summary(self, files=(), truncated=False, faults=()) -> dict:
        n = self.n
        out: dict = {
            "files": list(files),
            "cycles": n,
            "stop_rows": self.stop_rows,
            "safe_stop": self.safe_stop,
            "t_start": _finite_or_none(self.t_first) if n else None,
            "t_end": _finite_or_none(self.t_last) if n else None,
            "duration_s": _finite_or_none(self.t_last - self.t_first) if n > 1 else 0.0,
            "truncated": bool(truncated),
            "tf": self.tf,
            "tf_source": self.tf_source,
        }
        if n and "u" in self.names:
            c = {"max_abs_u": self.u_absmax, "total_variation_u": self.u_tv, "saturated_fraction": self.u_sat / n}
        else:
            c = {"max_abs_u": None, "total_variation_u": None, "saturated_fraction": None}
        out.update({k: _finite_or_none(v) for k, v in c.items()})
        out["tracking_error_source"] = self.e_source
        keys = ("sigma_at_tf", "sigma_at_half_tf", "max_abs_sigma_after_tf", "rms_sigma_after_tf", "max_abs_sigma")
        tr = {}
        if n and self.tf is not None and self.e_source is not None:
            dt = (self.t_second - self.t_first) if self.t_second is not None else 0.0

            def at(target):
                if target > self.t_last + 0.5 * dt or target not in self.near:
                    return None
                return self.near[target][1]

            after = self.n_after > 0
            tr = {"sigma_at_tf": at(self.tf), "sigma_at_half_tf": at(0.5 * self.tf),
                  "max_abs_sigma_after_tf": self.sup_after if after else None,
                  "rms_sigma_after_tf": math.sqrt(self.sq_after / self.n_after) if after else None,
                  "max_abs_sigma": self.sup_all}
        out.update({k: _finite_or_none(tr.get(k)) for k in keys})
        if n and "flags" in self.names:
            out["flag_counts"] = {name: self.flags[bit] for bit, name in FLAG_NAMES.items()}
        out["faults"] = [{"t": _finite_or_none(f.get("t")), "kind": f.get("kind"), "detail": f.get("detail")}
                         for f in faults if isinstance(f, dict)]
        out["load"] = ({"rms_error": math.sqrt(self.load_sq / self.load_n), "max_abs_error": self.load_sup,
                        "cycles": self.load_n} if self.load_n else None)
        return out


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


def analyse_log(log, max_points: int = MAX_PLOT_POINTS) -> Analysis:
    """:class:`Analysis` of a :class:`~epneu_rt.record.CycleLog` already in memory."""
    a = Analysis(log.names, log.metadata, max_points)
    if len(log):
        a.add(np.column_stack([log.column(c) for c in a.columns]))
    return a


def summarize(log) -> dict:
    """The numbers the report prints (JSON-safe), for a log in memory."""
    return analyse_log(log).summary(getattr(log, "files", []), log.truncated, log.faults)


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
    if s.get("load"):
        lines.append(f"  load: rms(F_ext - F_ext,ref) = {_fmt(s['load']['rms_error'])} N, max |F_ext - F_ext,ref| = "
                     f"{_fmt(s['load']['max_abs_error'])} N over {s['load']['cycles']} cycles")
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


def _default_out(path: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    stem = os.path.splitext(os.path.basename(path))[0]
    return os.path.join(folder, f"{stem}_report")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="epneu-report", description="Figures and summary of an epneu-rt MCAP log.")
    ap.add_argument("log", help="RUN.mcap (the first file of a rotated set)")
    ap.add_argument("--out", help="output folder (default: <stem>_report/ next to the log)")
    args = ap.parse_args(argv)
    try:   # the figures are the report's job: matplotlib is pyproject's [report] extra
        require_extra("report", "epneu-report", "matplotlib")
    except MissingExtra as exc:
        print(f"epneu-report: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    from .record import open_cycles

    path = args.log
    try:
        stream = open_cycles(path)
        a = Analysis(stream.names, stream.metadata)
        for batch in stream.batches(a.columns):
            a.add(batch)
    except FileNotFoundError:
        print(f"epneu-report: {path}: no such file", file=sys.stderr)
        return EXIT_UNREADABLE
    except (OSError, ValueError, KeyError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"epneu-report: cannot read {path}: {msg}", file=sys.stderr)
        return EXIT_UNREADABLE
    out_dir = args.out or _default_out(path)
    s = a.summary(stream.files, stream.truncated, stream.faults)
    make_figures(a, out_dir, s["tf"])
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

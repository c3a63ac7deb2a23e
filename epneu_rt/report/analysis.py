"""The report's numbers: a recorded run streamed batch by batch into an :class:`Analysis`
(the summary's figures, those of :mod:`epneu_rt.runtime.metrics`) and an :class:`Envelope` per
plotted series (each bucket's minimum and maximum, at their own times, so peaks survive). No
plotting here (:mod:`.figures`), no command line (:mod:`epneu_rt.report`).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..record.fields import FLAG_NAMES, FLAG_SAFE_STOP

#: cycles plotted sample by sample; a longer log is decimated as it streams by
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

"""What the live view's ``/epneu/status`` message and the terminal's status line say, counted
from the cycle rows as the MCAP writer hands them over (numpy per batch, no per-row Python):
state, latched faults, counters, the window's timing percentiles.

Its own module (split from :mod:`epneu_rt.record.live`, issue 28 item 4): the counting and the
wording are one job, serving them over Foxglove (:mod:`.live`) and forwarding them to a serving
daemon's bridge (:mod:`.forward`) are others.
"""
from __future__ import annotations

import json
import math
from typing import Sequence

import numpy as np

from .fields import FLAG_FAULTED, FLAG_OVERRUN, FLAG_SAFE_STOP, FLAG_SATURATED, FLAG_STALE

__all__ = ["StatusWatch", "status_line", "finite_number", "STATUS_SCHEMA", "MAX_LISTED_FAULTS"]

#: at most this many latched faults are listed in a status message
MAX_LISTED_FAULTS = 20

_PCT = {"type": "object", "properties": {k: {"type": "number"} for k in ("p50", "p99", "max")}}
STATUS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "epneu_rt.Status",
    "description": "Once a second: state, latched faults, counters, timing of the last second",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "loop time of the last cycle, s"},
        "state": {"type": "string", "description": "waiting | running | faulted | stopped; in serve mode the "
                  "daemon's state: starting | idle | arming | running | stopping | faulted"},
        "serve": {"type": "object", "description": "serve mode only: the daemon's status reply (epneu-ctl status --json)"},
        "experiment": {"type": "string", "description": "serve mode only: the running experiment's id"},
        "cycles": {"type": "integer", "description": "cycles so far"},
        "overruns": {"type": "integer", "description": "cycles flagged overrun so far"},
        "stale": {"type": "integer", "description": "cycles without a fresh sample so far"},
        "faults": {"type": "array", "description": "latched faults (first 20): t, kind, detail",
                   "items": {"type": "object"}},
        "fault_count": {"type": "integer", "description": "fault messages so far"},
        "abs_sigma": {"type": "number", "description": "|sigma| of the last cycle, m"},
        "y": {"type": "number", "description": "position of the last cycle, m"},
        "u": {"type": "number", "description": "control of the last cycle, V"},
        "window_s": {"type": "number", "description": "loop time the percentiles cover, s"},
        "window_cycles": {"type": "integer", "description": "cycles the percentiles cover"},
        "saturated_fraction": {"type": "number", "description": "saturated cycles in the window"},
        "compute_us": dict(_PCT, description="read-to-write compute time in the window, us"),
        "wakeup_us": dict(_PCT, description="wake-up latency in the window, us"),
        "max_compute_us": {"type": "number", "description": "largest compute time so far, us"},
        "max_wakeup_us": {"type": "number", "description": "largest wake-up latency so far, us"},
    },
}

def finite_number(v) -> bool:
    """A number, neither NaN nor infinite (what a status may print)."""
    return isinstance(v, (int, float)) and math.isfinite(v)


def _pct(values) -> dict:
    """p50/p99/max of ``values`` (a list of arrays or of numbers; NaN left out)."""
    if isinstance(values, list) and values and isinstance(values[0], np.ndarray):
        v = np.concatenate(values)
    else:
        v = np.asarray(values, dtype=np.float64)
    v = np.sort(v[~np.isnan(v)])
    if not v.size:
        return {"p50": None, "p99": None, "max": None}
    n = v.size
    return {"p50": float(v[(n - 1) // 2]), "p99": float(v[min(n - 1, int(math.ceil(0.99 * n)) - 1)]),
            "max": float(v[-1])}


class StatusWatch:
    """What the status message and the status line say, accumulated row by row."""

    def __init__(self, fields: Sequence[Sequence[str]]):
        idx = {f[0]: i for i, f in enumerate(fields)}
        self.i_t, self.i_sigma, self.i_u, self.i_y = idx["t"], idx["sigma"], idx["u"], idx["y"]
        self.i_flags, self.i_comp, self.i_wake = idx["flags"], idx["compute_us"], idx["wakeup_us"]
        self.cycles = self.overruns = self.stale = 0
        self.faulted = False
        self.safe_stop = False      # the final safe write has been logged
        self.last = None
        self.faults: list[dict] = []
        self.fault_count = 0
        self.max_comp = self.max_wake = 0.0
        self._reset_window()

    def _reset_window(self) -> None:
        self.w_comp: list = []      # arrays, one per batch of rows
        self.w_wake: list = []
        self.w_n = 0
        self.w_sat = 0
        self.w_t0 = None

    def rows(self, rows) -> None:
        """A batch of rows: a float array ``(k, nfields)`` as the ring hands them over (or
        any sequence of rows indexed by field). Counted with numpy, no per-row Python."""
        if not isinstance(rows, np.ndarray):
            if not len(rows):
                return
            rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or not rows.shape[0]:
            return
        fl, ic, iw = self.i_flags, self.i_comp, self.i_wake
        last_f = rows[-1, fl]
        if last_f == last_f and int(last_f) & FLAG_SAFE_STOP:
            # the final safe write (one row, the run's last): not a control cycle
            self.safe_stop = True
            rows = rows[:-1]
            if not rows.shape[0]:
                return
        f = rows[:, fl]
        f = np.where(np.isfinite(f), f, 0.0).astype(np.int64)
        if f.any():
            self.overruns += int(np.count_nonzero(f & FLAG_OVERRUN))
            self.stale += int(np.count_nonzero(f & FLAG_STALE))
            self.w_sat += int(np.count_nonzero(f & FLAG_SATURATED))
            if (f & FLAG_FAULTED).any():
                self.faulted = True
        comp = rows[:, ic].copy()
        wake = rows[:, iw].copy()
        self.w_comp.append(comp)
        self.w_wake.append(wake)
        self.w_n += comp.shape[0]
        m = np.fmax.reduce(comp)        # NaN only when every value is NaN
        if m == m:
            self.max_comp = max(self.max_comp, float(m))
        m = np.fmax.reduce(wake)
        if m == m:
            self.max_wake = max(self.max_wake, float(m))
        if self.w_t0 is None:
            self.w_t0 = float(rows[0, self.i_t])
        self.cycles += rows.shape[0]
        self.last = rows[-1].tolist()

    def fault(self, payload: bytes) -> None:
        self.fault_count += 1
        self.faulted = True
        if len(self.faults) < MAX_LISTED_FAULTS:
            try:
                f = json.loads(payload)
            except ValueError:
                f = {"kind": "unreadable fault message"}
            self.faults.append(f if isinstance(f, dict) else {"kind": str(f)})

    def state(self, stopped: bool = False) -> str:
        if stopped:
            return "stopped"
        if self.faulted:
            return "faulted"
        return "running" if self.last is not None else "waiting"

    def status(self, stopped: bool = False) -> dict:
        """The /epneu/status message; starts a new percentile window."""
        last = self.last
        t = last[self.i_t] if last is not None else None
        n = self.w_n
        msg = {
            "t": t, "state": self.state(stopped), "cycles": self.cycles, "overruns": self.overruns,
            "stale": self.stale, "faults": self.faults, "fault_count": self.fault_count,
            "abs_sigma": abs(last[self.i_sigma]) if last is not None else None,
            "y": last[self.i_y] if last is not None else None,
            "u": last[self.i_u] if last is not None else None,
            "window_s": (t - self.w_t0) if (n and t is not None) else 0.0, "window_cycles": n,
            "saturated_fraction": self.w_sat / n if n else None,
            "compute_us": _pct(self.w_comp), "wakeup_us": _pct(self.w_wake),
            "max_compute_us": self.max_comp, "max_wakeup_us": self.max_wake,
        }
        self._reset_window()
        return msg

    def line(self) -> str:
        return status_line(self)


def status_line(w: "StatusWatch") -> str:
    """The terminal's one-line status: t, |sigma|, u, overruns, faults."""
    last = w.last
    if last is None:
        return "epneu-run: waiting for the first cycle"

    def num(v, scale=1.0, fmt="%.3g"):
        return fmt % (v * scale) if finite_number(v) else "n/a"

    if w.faults:
        kinds = sorted({str(f.get("kind")) for f in w.faults})
        faults = f"{w.fault_count} ({', '.join(kinds)})"
    else:
        faults = "latched" if w.faulted else "none"
    return (f"epneu-run: t = {num(last[w.i_t], fmt='%.1f')} s  |sigma| = {num(abs(last[w.i_sigma]), 1e3)} mm"
            f"  u = {num(last[w.i_u], fmt='%+.3f')} V  overruns {w.overruns}  faults {faults}")

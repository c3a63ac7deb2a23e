"""One calibration run on the session's parts: the backend, the one Runtime loop with the
:class:`~.staircase.Staircase` as its controller, the recorder, the locks.

    CalibrationSession(cfg, plan, model, stop=stop, friction=...).execute() -> CalibrationRun

The stages are :class:`epneu_rt.session.Session`'s (``epneu-run``'s): ``build`` (the backend,
the controller, a :class:`~epneu_rt.runtime.loop.Runtime` over one segment), ``arm`` (the bench
opened; no design, no arming prediction: the staircase starts from wherever the carriage is),
``start_recorder`` (the session's: ``record.enabled``, ``record.path``, the MCAP log's metadata
with the plan as its design), ``run`` (the loop until the schedule ends, a fault or a stop) and
``close`` (the bench at the safe value and closed, the log drained). The segment is the
calibration's: no duration (the schedule ends it), a fault always ends it
(``safety.on_fault`` aside), its supervisor always on (``safety.enabled: false`` does not
switch a calibration's checks off), the load actuator not commanded (the load must be off or
constant).
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass

from ..errors import ConfigError
from ..session import BenchUnavailable, Session, check_paths, held_locks
from .fits import ChamberModel, fit_staircase
from .staircase import Plan, Staircase

log = logging.getLogger("epneu_rt.calibrate")


@dataclass
class CalibrationRun:
    """What the loop did: the controller (its records and outcome), the first fault latched
    ``(t, kind, detail)`` or None, the segment's stop reason, the recorder's counts, wall s."""
    staircase: Staircase
    fault: tuple | None
    faults: list
    stop_reason: str | None
    cycles: int
    record: dict
    wall_s: float

    @property
    def completed(self) -> bool:
        return self.fault is None and self.staircase.outcome is not None

    def log_incomplete(self) -> bool:
        r = self.record
        return bool(r.get("failure") or r.get("error") or r.get("dropped") or r.get("lost"))


class CalibrationSession(Session):
    """The session's stages with the calibration's controller (module docstring)."""

    def __init__(self, cfg: dict, plan: Plan, model: ChamberModel, *, friction: bool = False, stop=None):
        super().__init__(cfg, stop)
        self.plan, self.model, self.with_friction = plan, model, friction

    def build(self) -> None:
        from ..assemble import build_backend

        cfg, plan = self.cfg, self.plan
        fast = cfg["loop"]["mode"] == "fast"
        self.backend = build_backend(cfg)
        self.controller = ctl = Staircase(
            plan, cfg["loop"]["rate_hz"], cfg["limits"]["u_max"], friction=self.with_friction,
            fit_between=self._band_edges, fit_in_cycle=fast)
        self.design = {"kind": "calibration", "tf": plan.duration(), "plan": asdict(plan),
                       "friction": self.with_friction}
        self.prediction = {}            # the log's "arming": nothing predicted (open loop, small commands)
        self._wall0 = time.perf_counter()

    def _band_edges(self, rec):
        """Between the phases: the staircase's fit -> the band's edges (u+, u-)."""
        fit, ws = fit_staircase(rec, self.model, self.plan.settle_s)
        self.staircase_fit = (fit, ws)
        return fit.u_plus, fit.u_minus

    def arm(self) -> None:
        """Open the bench, the outputs at the safe value (BenchUnavailable: it would not open);
        then the loop over one segment, armed now (its first cycle's start delay counts from
        here, as from epneu-run's design)."""
        from hal import HalError

        from ..runtime.loop import Runtime
        from ..runtime.segment import Segment

        cfg = self.cfg
        try:
            self.backend.open()
        except HalError as exc:
            raise BenchUnavailable(f"cannot open the bench ({cfg['hal']['backend']}): {exc}") from None
        self.backend.safe_state()
        seg = Segment("calibration", cfg, self.controller, None, duration=0.0, exit_on_fault=True,
                      design=self.design, armed_at=time.monotonic())
        seg.sup.enabled = True
        seg.load_on, seg.load_ref = False, None
        self.runtime = Runtime(cfg, self.backend, segment=seg)
        self.controller.on_end = self.runtime.end_segment
        self.stop.attach(self.runtime)

    def run(self, progress=None) -> None:
        """The loop, until the schedule ends (``Runtime.end_segment``), a fault or a stop. In
        real time with the friction phase the band's fit runs on a thread: the loop's timer
        sleeps without the GIL (``other_threads``)."""
        plan, cfg = self.plan, self.cfg
        log.info("calibration: %d levels per sign up to %g V, %g s each (about %.1f s), band %g mm; log %s",
                 plan.levels, plan.amplitude, plan.hold_s, plan.duration(), plan.band_m * 1e3,
                 cfg["record"]["path"] if cfg["record"]["enabled"] else "off (record.enabled: false)")
        self._wall0 = time.perf_counter()
        fast = cfg["loop"]["mode"] == "fast"
        self.runtime.run(until_stopped=True, other_threads=self.with_friction and not fast)

    def outcome(self, rec_stats: dict) -> CalibrationRun:   # Session.execute's last stage
        """The run's :class:`CalibrationRun` once the session closed (``rec_stats``: the recorder's)."""
        rt = self.runtime
        if rt is None:                      # a stop before the bench was opened
            return CalibrationRun(self.controller, None, [], self.stop.reason, 0, rec_stats, self.wall_s)
        return CalibrationRun(self.controller, rt.sup.fault, list(rt.sup.faults), rt.stop_reason or self.stop.reason,
                              rt.cycles, rec_stats, self.wall_s)


def run_calibration(cfg: dict, plan: Plan, model: ChamberModel, *, friction: bool = False, stop=None,
                    summary_path: str | None = None, output_path: str | None = None) -> CalibrationSession:
    """A calibration from a validated configuration: the paths checked (the log's and the
    summary's as ``epneu-run`` checks them), the log and the bench locked, then the session.
    Raises ConfigError, LockHeld (exit 2), RecordingError (the writer could not start),
    BenchUnavailable (exit 1). Returns the session (its ``result``: :class:`CalibrationRun`)."""
    check_paths(cfg, summary_path)
    if output_path is not None and cfg["record"]["enabled"]:
        if os.path.abspath(cfg["record"]["path"]) == os.path.abspath(output_path):
            raise ConfigError("record.path", f"{cfg['record']['path']} is also --output")
    with held_locks(cfg):
        session = CalibrationSession(cfg, plan, model, friction=friction, stop=stop)
        session.result = session.execute()
    return session

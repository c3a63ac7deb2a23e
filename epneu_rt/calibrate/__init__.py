"""``epneu-calibrate``: the servo-valves' null offset and dead band, measured on the bench.

    epneu-calibrate --config FILE [--config FILE2 ...] [--set key=value ...] --output cal.yaml
                    [--fast] [--friction] [--amplitude V] [--levels N] [--hold S] [--band M]
                    [--max-speed M/S] [--summary FILE.json]

A short open-loop experiment through the HAL (the same backends as ``epneu-run``), run as a
controller on the daemon's one loop (``runtime.loop.Runtime``: its clocks, its Supervisor, its
MCAP recorder): an alternating staircase of small commands u (u_P = u, u_N = -u) around 0 V,
+a1, -a1, +a2, -a2, ... up to ``--amplitude``, each held ``--hold`` s, while the position and
both chamber pressures are recorded and supervised. From each hold it estimates the valve's
*opening* in the controller model's volts (the u that eq. (1), with the configuration's model
of the bench - volumes, area, phi, psi, i.e. ``plant`` with ``controller.model`` - needs to
explain the measured mass flows), then fits the dead-band map

    opening(u) = k+ (u - u+)   for u > u+
                 0             for u- <= u <= u+
                 k- (u - u-)   for u < u-

The plant adds its null offset to the command and the dead band sits around the spool's
zero, so the band [u-, u+] = [-d - offset, d - offset]: offset = -(u+ + u-)/2 and the dead
zone d = (u+ - u-)/2. k+ and k- (ideally 1) check the model's volts-to-flow scale.

Mass flow from the measurements, per chamber (eq. (1), polytropic): d(p V^k) = krT V^(k-1) q dt
with q = phi(p) + psi(p) u_eff in the chamber P (minus in the chamber N): integrated over the
hold, p V^k / (krT) - int V^(k-1) phi dt = const + u_eff int V^(k-1) psi dt, a straight line
in u_eff fitted by least squares over the hold's samples (both chambers, one u_eff). Exact
for the model whether the carriage is stuck or moving (stick-slip included); the friction
does not enter. See docs/calibration.md (experiment, keys, accuracy, safety, the bench).

With ``--friction``, a second phase follows (the load off or constant): per direction, the
carriage left to stick with the valve closed, then a small opening beyond the band's edge
raises the pressure difference slowly until it breaks away (the drive force there is
F_ext + F_s one way, F_ext - F_s the other), then a larger one slides it above three Stribeck
velocities (the force balance M a = S (p_P - p_N) - b_v v - F_ext - F_c), twice each way
(:func:`~.fits.fit_friction`).

Output: a configuration fragment for ``epneu-run --config bench.yaml --config cal.yaml``::

    controller:
      compensation:
        valve_offset: <V>
        valve_dead_zone: <V>
        coulomb_friction: <N>     # with --friction
        static_friction: <N>      # with --friction

with a comment header (date, configuration, experiment, fit residuals, 2-sigma uncertainty);
the run's cycle log at ``record.path`` (``record.enabled``), as ``epneu-run``'s.

Exit codes (as epneu-run): 0 calibration written; 2 bad configuration or option (one line
naming it); 1 the bench could not be opened; 3 the experiment aborted (a limit, a HAL fault,
a stop signal: outputs at the safe value at once) or was inconclusive (nothing written);
4 written, but the cycle log is incomplete.

The package, one job a module: :mod:`.fits` (pure functions: samples -> openings -> the
dead-band map; friction), :mod:`.staircase` (the plan and the controller the loop runs),
:mod:`.experiment` (the session's stages with that controller), :mod:`.output` (the fragment
and its header), :mod:`.cli` (the command line).
"""
from .cli import main, parse_args
from .experiment import CalibrationRun, CalibrationSession, run_calibration
from .fits import (ChamberModel, DeadBandFit, FrictionFit, Inconclusive, OpeningEstimate, Record, Span, Window,
                   estimate_opening, fit_dead_band, fit_friction, fit_staircase, windows)
from .output import fragment, render
from .staircase import FRICTION_DEFAULTS, Plan, Staircase

__all__ = ["CalibrationRun", "CalibrationSession", "ChamberModel", "DeadBandFit", "FRICTION_DEFAULTS", "FrictionFit",
           "Inconclusive", "OpeningEstimate", "Plan", "Record", "Span", "Staircase", "Window", "estimate_opening",
           "fit_dead_band", "fit_friction", "fit_staircase", "fragment", "main", "parse_args", "render",
           "run_calibration", "windows"]

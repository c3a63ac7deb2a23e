"""Calibration's result as the operator gets it: the configuration fragment (the keys of
docs/calibration.md) and the YAML file with its comment header."""
from __future__ import annotations

from .fits import DeadBandFit, FrictionFit, Window


def fragment(fit: DeadBandFit, friction: FrictionFit | None = None) -> dict:
    """The configuration fragment (the keys of docs/calibration.md)."""
    comp = {"valve_offset": round(fit.valve_offset, 6), "valve_dead_zone": round(fit.valve_dead_zone, 6)}
    if friction is not None:
        comp["coulomb_friction"] = round(max(0.0, friction.coulomb_friction), 2)
        comp["static_friction"] = round(max(0.0, friction.static_friction), 2)
    return {"controller": {"compensation": comp}}


def render(fit: DeadBandFit, ws: list[Window], info: dict, friction: FrictionFit | None = None) -> str:
    """The YAML file: comment header, then the fragment."""
    import yaml

    def mv(v):
        return f"{v * 1e3:+.2f} mV"

    lines = [
        f"# epneu-calibrate {info['version']}, {info['date']}: valve null offset and dead band"
        + (", friction" if friction is not None else ""),
        f"# configuration: {info['config']}" + (f"; --set {' '.join(info['sets'])}" if info["sets"] else ""),
        f"# bench: {info['backend']} ({info['mode']}); experiment {info['duration_s']:.2f} s, "
        f"{len(ws)} windows, |u| <= {info['amplitude']:g} V, the carriage within "
        f"{info['max_excursion_m'] * 1e3:.2f} mm of its start, {info['recentres']} recentring(s)",
        f"# band edges: u+ = {mv(fit.u_plus)}, u- = {mv(fit.u_minus)} (flow for u outside); "
        f"opening per volt beyond them {fit.k_plus:.3f} / {fit.k_minus:.3f} of the model's "
        "(1 = the configuration's volts-to-flow scale is right)",
        f"# fit: {fit.n_points} points ({fit.n_above} above, {fit.n_below} below the band), residual rms "
        f"{fit.residual_rms * 1e3:.3f} mV of opening; 2-sigma: offset +-{2e3 * fit.se_offset:.2f} mV, "
        f"dead zone +-{2e3 * fit.se_dead_zone:.2f} mV",
        "# merge: epneu-run --config <bench.yaml> --config <this file>  (docs/calibration.md)",
    ]
    if friction is not None:
        f = friction
        lines.insert(-1, f"# friction ({info.get('friction_s', 0.0):.1f} s, two breakaways and two slides each way): breakaway "
                     f"drive forces {', '.join(f'{x:+.1f}' for x in f.breakaway)} N -> static {f.static_friction:.1f} N "
                     f"(+-{2 * f.se_static:.1f}), external force {f.external_force:+.1f} N; sliding above "
                     f"{(f.slide_speed or info.get('friction_min_speed', 0.03)):.3g} m/s ({f.n_sliding} samples) -> Coulomb {f.coulomb_friction:.1f} N "
                     f"(+-{2 * f.se_coulomb:.1f}); stribeck_velocity not identified")
    if not (0.7 <= fit.k_plus <= 1.4 and 0.7 <= fit.k_minus <= 1.4):
        lines.append("# WARNING: the measured flow gain is far from the model's: check plant.valve.flow_scale / "
                     "controller.model.psi_plus, psi_minus before trusting the controller")
    return "\n".join(lines) + "\n" + yaml.safe_dump(fragment(fit, friction), sort_keys=False)


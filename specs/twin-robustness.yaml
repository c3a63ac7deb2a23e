# The bench twin's robustness table (docs/bench_twin.md, "before"): today's controller on each
# plant effect alone, the 8 cases, realistic sensors, F_ext = 500 sin 0.5t, flow scale 1
# (research/twin-table prints the same rows, plus the link delay, sensor offsets and the
# combined twin, which sit in other sections of the configuration).
#
#     epneu-sweep specs/twin-robustness.yaml      # -> runs/sweeps/twin-robustness/
name: twin-robustness
description: today's controller on each bench-twin plant effect x 8 cases
base: ../configs/ideal.yaml
grid:
  plant:
    none: {}
    coulomb_15N: {coulomb_friction: 15.0}
    coulomb_25N: {coulomb_friction: 25.0}
    coulomb_50N: {coulomb_friction: 50.0}
    coulomb_100N: {coulomb_friction: 100.0}
    stribeck_50N_80N: {coulomb_friction: 50.0, static_friction: 80.0, stribeck_velocity: 0.01}
    valve_80Hz: {valve: {bandwidth_hz: 80.0, damping: 0.7}}
    valve_60Hz: {valve: {bandwidth_hz: 60.0, damping: 0.7}}
    valve_40Hz: {valve: {bandwidth_hz: 40.0, damping: 0.7}}
    dead_zone_2mV: {valve: {dead_zone: 0.002}}
    dead_zone_20mV: {valve: {dead_zone: 0.02}}
    offset_20mV: {valve: {offset: 0.02}}
    offset_50mV: {valve: {offset: 0.05}}
  reference:
    sine: {kind: sine, amplitude: 0.04, omega: 1.0}
    constant: {kind: constant, value: 0.04}
  controller.tf: [2.0, 3.0, 4.0, 5.0]
collect:
  - {key: tracking.sigma_at_tf, label: "abs σ(tF) mm", scale: 1000, format: ".3f"}
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".3f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".3f"}
bounds:                          # issue 12's target on the twin
  - tracking.sigma_at_tf <= 5e-4
  - tracking.max_abs_sigma_after_tf <= 5e-4
report:
  metric: tracking.max_abs_sigma_after_tf
  heatmap: [controller.tf, reference]
  facet: plant

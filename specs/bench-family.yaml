# Issue 24's bench family: 200 benches drawn around the twin x {sine, constant}, the main job's
# controller as configured (its compensation as written in the base: a calibrated controller
# takes its own values from epneu-calibrate on each bench, issue 24 item 3). Ranges justified in
# docs/bench_twin.md, "The bench family".
#
#     epneu-sweep specs/bench-family.yaml          # -> runs/sweeps/bench-family/
#     research/control-targets --config FILE --family   # the same with another base
#
# A run passes when it exits 0 (no fault: the supervisor is on, as in the base) and stays within
# 0.5 mm after tF. backend.end_stop_hit is collected for "100 % without end stop".
name: bench-family
description: 200 benches around the twin x {sine, constant}, within 0.5 mm after tF, no fault
base: ../configs/sim.yaml
overrides:
  # the controller keeps the nominal mass when the bench's differs: the 3.4 kg carriage plus the
  # load cylinder's 0.6 kg rod (configs/sim.yaml's model; a base without the load model, e.g.
  # setting G on configs/twin.yaml + twin-tuned.yaml: --set controller.model.mass=3.4)
  controller.model.mass: 4.0
draws:
  n: 200
  seed: 24
  keys:
    plant.coulomb_friction: {dist: uniform, low: 40.0, high: 80.0}       # N
    plant.static_friction: {dist: uniform, low: 60.0, high: 110.0}       # N breakaway (<= Coulomb: no peak)
    plant.stribeck_velocity: {dist: log-uniform, low: 0.003, high: 0.03} # m/s, a decade
    plant.valve.bandwidth_hz: {dist: uniform, low: 45.0, high: 90.0}
    plant.valve.damping: {dist: uniform, low: 0.5, high: 0.9}
    plant.valve.dead_zone: {dist: uniform, low: 0.0, high: 0.03}         # V
    plant.valve.offset: {dist: uniform, low: -0.04, high: 0.04}          # V
    sim.delay_cycles.command: {dist: integers, low: 1, high: 2}          # loop periods
    plant.mass: {dist: uniform, low: 3.23, high: 3.57}                   # kg, 3.4 +- 5 %
    controller.tf: {dist: uniform, low: 2.0, high: 5.0}                  # s
    sensors.seed: {dist: integers, low: 0, high: 1000000}                # each bench its own noise
grid:
  reference:
    sine: {kind: sine, amplitude: 0.04, omega: 1.0}
    constant: {kind: constant, value: 0.04}
collect:
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".3f"}
  - {key: tracking.sigma_at_tf, label: "abs σ(tF) mm", scale: 1000, format: ".3f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".2f"}
  - {key: control.total_variation_u, label: "TV(u) V", format: ".0f"}
  - {key: backend.end_stop_hit, label: "end stop"}
  - {key: stop_reason, label: "stop"}
bounds:
  - tracking.max_abs_sigma_after_tf <= 5e-4
report:
  metric: tracking.max_abs_sigma_after_tf
  rows: 5

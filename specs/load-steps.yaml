# Issue 24's load checks on the main job: a +150 N and a +300 N step at 4 s, and 200 N at 2 Hz,
# each added to the configuration's F_ext = 500 sin 0.5t, with the supervisor on (must not
# fault) and off (must not reach the stroke end). The step comes after tF = 2 s, so the sup
# after tF is the step's peak wherever it exceeds the ~0.48 mm before it; research/control-targets
# also gives the peak from 0.5 s after the step (it needs the log).
# The main job's load actuator (pid_cylinder, commanded by the daemon) refuses a step reference
# at arming (load.max_rate), as a bench should; so the rows run as issue 24 wrote them, the
# exact force on the carriage: the load not commanded, plant.load_actuator ideal (the same as
# research/control-targets' default, --load-steps ideal; the load cylinder's rod, seals and air
# spring are then not on the carriage).
#
#     epneu-sweep specs/load-steps.yaml          # -> runs/sweeps/load-steps/
name: load-steps
description: +150 N / +300 N steps at 4 s and 200 N at 2 Hz on the main job, supervisor on and off
base: ../configs/sim.yaml
overrides:
  load.enabled: false
  plant.load_actuator.kind: ideal
grid:
  disturbance:
    step_150N: [{kind: sine, amplitude: 500.0, omega: 0.5}, {kind: step, amplitude: 150.0, at: 4.0}]
    step_300N: [{kind: sine, amplitude: 500.0, omega: 0.5}, {kind: step, amplitude: 300.0, at: 4.0}]
    sine_200N_2Hz: [{kind: sine, amplitude: 500.0, omega: 0.5}, {kind: sine, amplitude: 200.0, omega: 12.566370614359172}]
  safety.enabled: [true, false]
collect:
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".3f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".2f"}
  - {key: backend.end_stop_hit, label: "end stop"}
  - {key: stop_reason, label: "stop"}
bounds:                               # the targets: 150 N <= 2 mm; 300 N <= 5 mm; 200 N at 2 Hz <= 2 mm
  - tracking.max_abs_sigma_after_tf <= 2e-3     # (the 300 N rows: read against 5 mm)
report:
  metric: tracking.max_abs_sigma_after_tf
  heatmap: [safety.enabled, disturbance]

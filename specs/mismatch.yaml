# Robustness to a wrong model: the controller's mass and friction off by ±20 % (the four sign
# combinations) on the 8 cases, realistic sensors, for the two configurable finalists of the
# output-feedback study (Levant L = 10, the default; and controller.estimator: kalman).
# The spec form of research/study-output-feedback's mismatch part (its filtering_L10 finalist is
# put in place by code, not by a configuration key, and is not in this spec).
#
#     epneu-sweep specs/mismatch.yaml             # -> runs/sweeps/mismatch/
name: mismatch
description: ±20 % mass/friction mismatch x 8 cases, realistic sensors
base: ../configs/ideal.yaml
grid:
  controller.estimator:
    levant_L10: auto
    kalman: kalman
  controller.model.mass: [2.72, 4.08]        # 3.4 kg -20 %, +20 %
  controller.model.friction: [40.0, 60.0]    # 50 N s/m -20 %, +20 %
  reference:
    sine: {kind: sine, amplitude: 0.04, omega: 1.0}
    constant: {kind: constant, value: 0.04}
  controller.tf: [2.0, 3.0, 4.0, 5.0]
collect:
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".3f"}
  - {key: tracking.sigma_at_tf, label: "abs σ(tF) mm", scale: 1000, format: ".3f"}
  - {key: control.total_variation_u, label: "TV(u) V", format: ".2f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".3f"}
bounds:
  - tracking.max_abs_sigma_after_tf <= 2e-3   # the study's mismatch acceptance
report:
  metric: tracking.max_abs_sigma_after_tf
  heatmap: [controller.model.mass, controller.model.friction]
  facet: controller.estimator                  # worst over the 8 cases in each cell

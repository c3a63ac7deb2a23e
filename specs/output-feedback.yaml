# The output-feedback study (docs/output_feedback.md) as a spec: every candidate that a
# configuration key expresses, on the 8 cases, realistic sensors (1 um position quantum,
# 300 Pa pressure noise), F_ext = 500 sin 0.5t. The two candidates that lost and exist only as
# code (research/estimators/: kalman_input, pressure_accel) stay in research/study-output-feedback.
#
#     epneu-sweep specs/output-feedback.yaml      # -> runs/sweeps/output-feedback/
name: output-feedback
description: output-feedback candidates x 8 cases, realistic sensors
base: ../configs/ideal.yaml
overrides:
  safety.enabled: false        # as the study: a diverging candidate runs on (the table says so)
grid:
  controller:
    levant_L10: {}                                              # the default
    levant_L10_printed: {psi_form: printed}
    levant_L3: {differentiator: {L: 3.0}}
    levant_L30: {differentiator: {L: 30.0}}
    levant_L100: {differentiator: {L: 100.0}}
    filtering_L10: {estimator: levant_filtering, differentiator: {L: 10.0}}
    filtering_L30: {estimator: levant_filtering, differentiator: {L: 30.0}}
    kalman: {estimator: kalman}
    kalman_qP1e7: {estimator: kalman, kalman: {q_pneumatic: 1.0e7}}
    obs_k30: {observer: {k1: 30.0, k2: 30.0}}
    obs_k300: {observer: {k1: 300.0, k2: 300.0}}
    obs_paper: {observer: {k1: 700.0, k2: 1000.0, rho: 1000.0}}
    obs_G_0_10_1: {observer: {G: [0.0, 10.0, 1.0]}}
    track_soft: {tracking_q: [1.0e4, 1.0e2, 1.0]}
    track_stiff: {tracking_q: [1.0e9, 1.0e6, 1.0e3]}
    track_none: {tracking_q: null}
    kalman_track_stiff: {estimator: kalman, tracking_q: [1.0e9, 1.0e6, 1.0e3]}
  reference:
    sine: {kind: sine, amplitude: 0.04, omega: 1.0}
    constant: {kind: constant, value: 0.04}
  controller.tf: [2.0, 3.0, 4.0, 5.0]
collect:
  - {key: tracking.sigma_at_half_tf, label: "abs σ(tF/2) mm", scale: 1000, format: ".3f"}
  - {key: tracking.sigma_at_tf, label: "abs σ(tF) mm", scale: 1000, format: ".3f"}
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".3f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".3f"}
  - {key: control.total_variation_u, label: "TV(u) V", format: ".2f"}
bounds:                          # the study's acceptance
  - tracking.sigma_at_tf <= 5e-4
  - tracking.max_abs_sigma_after_tf <= 5e-4
  - tracking.sigma_at_half_tf >= 2e-3
  - control.max_abs_u <= 10
report:
  metric: tracking.max_abs_sigma_after_tf
  heatmap: [controller.tf, reference]
  facet: controller

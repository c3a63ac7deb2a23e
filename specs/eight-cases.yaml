# The 8-case table (tF in {2, 3, 4, 5} x {sine, constant}) for the three controllers of the
# control-core issue, exact states, one row per run (it replaced the hand-written scripts/eight-cases).
#
#     epneu-sweep specs/eight-cases.yaml          # -> runs/sweeps/eight-cases/
#
# Each run is `epneu-run --config configs/ideal.yaml --fast --no-record --set ...` (10 s,
# F_ext = 500 sin 0.5t, 1 ms ZOH). The old script ran epneu_rt.simulate without the
# arming check; here every run is armed as the daemon arms it (a refused run is a row, exit 2).
name: eight-cases
description: 8-case table, exact states, three controllers
base: ../configs/ideal.yaml
overrides:
  sensors.ideal: true          # exact states
  safety.enabled: false        # a diverging case runs to the end instead of latching a fault
grid:
  controller:                  # labelled values: a partial controller section each
    ismc: {}                                  # 2-DOF tracking gain (the default)
    ismc_paper_law: {tracking_q: null}        # eq. (14) as printed
    ism_sign: {kind: ism_sign}                # [18]
  reference:
    sine: {kind: sine, amplitude: 0.04, omega: 1.0}
    constant: {kind: constant, value: 0.04}
  controller.tf: [2.0, 3.0, 4.0, 5.0]
collect:
  - {key: tracking.sigma_at_half_tf, label: "abs σ(tF/2) mm", scale: 1000, format: ".3f"}
  - {key: tracking.sigma_at_tf, label: "abs σ(tF) mm", scale: 1000, format: ".4f"}
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".4f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".3f"}
  - {key: control.total_variation_u, label: "TV(u) V", format: ".2f"}
bounds:
  - tracking.max_abs_sigma_after_tf <= 5e-4
  - control.max_abs_u <= 10
report:
  metric: tracking.max_abs_sigma_after_tf
  heatmap: [controller.tf, reference]
  facet: controller

# Monte Carlo: 200 draws of tF, the plant's mass (the controller's model stays nominal) and
# the sensor noise seed, on the paper's scenario with the bench's sensors.
#
#     epneu-sweep specs/monte-carlo.yaml          # -> runs/sweeps/monte-carlo/
name: monte-carlo
description: 200 draws of tF, plant mass ±5 % (1 sigma), sensor seed
base: ../configs/ideal.yaml
overrides:
  controller.model: {mass: 3.4, friction: 50.0}   # the controller keeps the nominal model
draws:
  n: 200
  seed: 15
  keys:
    controller.tf: {dist: uniform, low: 2.0, high: 5.0}
    plant.mass: {dist: normal, mean: 3.4, std: 0.17}
    sensors.seed: {dist: integers, low: 0, high: 1000000}
collect:
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".4f"}
  - {key: tracking.rms_sigma_after_tf, label: "rms after tF mm", scale: 1000, format: ".4f"}
  - {key: tracking.sigma_at_tf, label: "abs σ(tF) mm", scale: 1000, format: ".4f"}
  - {key: control.max_abs_u, label: "max abs u V", format: ".3f"}
bounds:
  - tracking.max_abs_sigma_after_tf <= 5e-4
  - control.max_abs_u <= 10

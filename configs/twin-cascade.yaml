# Issue 24's force cascade on the bench twin WITHOUT the load model (the exact F_ext), as an
# overlay over the former main job, setting G (configs/twin.yaml + configs/twin-tuned.yaml):
#   epneu-run --config configs/twin.yaml --config configs/twin-tuned.yaml --config configs/twin-cascade.yaml [--fast]
# (configs/sim.yaml is now the twin with its load actuator and this cascade calibrated on it,
# twin-load-cascade.yaml: merged over sim.yaml this file puts the unloaded twin's calibration
# back, which that bench does not have.)
# A position loop over a pressure-difference (force) loop that keeps the chambers' air spring,
# the paper's nominal trajectory (Q = I, delta(t)) as the desired motion, the Kalman's
# force-level disturbance estimate, and the seals' friction flip fed forward at a reversal of
# the desired velocity while the piston sticks (docs/control.md, "The force cascade"). The
# friction values are epneu-calibrate's on the twin (docs/calibration.md: `epneu-calibrate
# --config configs/twin.yaml --set disturbance=[] --fast --friction`), not the twin's true
# 60/90 N; on another bench, calibrate it and put its values here. Against setting G on the
# exact F_ext (docs/control.md, "Against today's setting G"): a quieter command and stiffer
# against loads, but not better tracking in the 8 cases.
controller:
  kind: force_cascade
  cascade: {force_bandwidth_hz: 15.0, position_pole_hz: 7.0, mode_damping: 0.3, force_integral_hz: 0.0,
            air_spring: keep, stick_velocity: 0.002}
  # the sensors' real noise (sim.yaml's 38.4 Pa was searched for G's observer)
  kalman: {r_pressure: 300.0}
  # epneu-calibrate --friction on the twin; friction_velocity: reference (sim.yaml's) is whose
  # reversal the flip follows
  compensation: {valve_offset: 0.0, valve_dead_zone: 0.0, coulomb_friction: 59.53, static_friction: 89.67}

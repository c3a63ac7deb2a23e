# Issue 24's force cascade on the twin with its load actuator (issue 27 item 3): with the
# overlays before it, the main job, configs/sim.yaml (which is this chain written out; merged
# over sim.yaml it changes nothing):
#   epneu-run --config configs/twin.yaml --config configs/twin-tuned.yaml --config configs/twin-load.yaml \
#             --config configs/twin-cascade.yaml --config configs/twin-load-cascade.yaml [--fast]
# What changes against twin-cascade.yaml, all from what a user of this bench has:
# * the friction values are epneu-calibrate's on the bench WITH the load actuator attached
#   (`epneu-calibrate --config configs/sim.yaml --config configs/twin-load.yaml --set
#   disturbance=[] --fast --friction`: static 104.87 N, Coulomb 109.91 N; the load cylinder's
#   rod seals and its PID's drag come in; the twin's own seals alone gave 89.67 / 59.53 N);
# * the controller's mass is the carriage plus the load actuator's rod, 3.4 + 0.6 kg (the load
#   cylinder's data, docs/load_actuator.md; epneu-calibrate does not measure the mass);
# * the flip starts from the load the last slide saw (flip_target: last_slide), docs/control.md.
# * a notch on the force error at the carriage's mode with the load cylinder's air spring
#   (30.1 Hz; docs/control.md, "Round 6c: the load cylinder's mode").
# The 8 cases: all within 0.5 mm after tF (docs/control.md, "With the load actuator").
controller:
  cascade: {flip_target: last_slide, notch_hz: 30.1, notch_width: 1.2, notch_depth: 0.35}
  model: {mass: 4.0}
  compensation: {coulomb_friction: 109.91, static_friction: 104.87}

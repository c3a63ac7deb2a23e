# The bench twin as a fragment to merge over another configuration, e.g. the CAN rehearsal:
#   epneu-emulator --config configs/bench.yaml --config configs/twin-overlay.yaml --set can.channel=vcan0
#   epneu-run      --config configs/bench.yaml --config configs/twin-overlay.yaml \
#                  --config configs/twin-tuned.yaml --set can.channel=vcan0
# (scripts/hil-vcan does this: HIL_PLANT=twin, the default). The plant, sensor and link keys are
# configs/twin.yaml's (values justified in docs/bench_twin.md); the emulator's world uses them,
# the daemon's CAN backend ignores them. The controller's model here knows the twin's flow scale;
# the controller setting for the twin is configs/twin-tuned.yaml (the main job's, configs/sim.yaml;
# tests/test_twin_control.py checks the merge against configs/sim.yaml).
controller:
  model:
    psi_plus: [-1.4579792314360335e-31, 2.6014001735092323e-25, -1.8035953344294996e-19, 5.734009783600964e-14, -8.311349484453076e-09, 0.001915318911257092]
    psi_minus: [8.508654124852792e-32, -1.8326419778185164e-25, 1.5211174401527206e-19, -6.081583102202712e-14, 1.3914788351421264e-08, -0.0008740230327859086]
sensors:
  ideal: false
  position_resolution: 1.0e-6
  pressure_noise: 300.0
plant:
  coulomb_friction: 60.0
  static_friction: 90.0
  stribeck_velocity: 0.01
  valve: {flow_scale: 0.1, bandwidth_hz: 60.0, damping: 0.7, dead_zone: 0.02, offset: 0.03}
  start: equilibrium
sim:
  delay_cycles: {command: 1, measurement: 1}

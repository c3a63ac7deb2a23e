# The bench twin (issue 12, part 1): configs/ideal.yaml's scenario on a plant with the bench's
# non-idealities. Every value is chosen and justified in docs/bench_twin.md; the volts-to-flow
# scale is settled in docs/control.md ("Volts to flow"). The controller here is the paper's gains
# with the model's flow scale, which do not hold on this plant (docs/bench_twin.md, "Robustness
# before"); the main job, configs/sim.yaml, is this file with configs/twin-tuned.yaml merged over
# it (the controller that holds). research/twin-probe and research/twin-search start from here.
hal:
  backend: sim
loop:
  rate_hz: 1000
  mode: realtime          # `--fast` runs it in simulated time
  duration: 10.0
  overrun_policy: count   # as configs/sim.yaml: the simulated plant cannot be hurt by a late cycle
controller:
  kind: ismc
  tf: 2.0
  q: [1.0, 1.0, 1.0]
  tracking_q: [1.0e6, 1.0e4, 1.0e2]
  psi_form: estimated_acceleration
  estimator: auto
  differentiator: {L: 10.0}
  observer: {k1: 100.0, k2: 100.0, G: [0.0, 0.0, 1.0], rho: 40.0, discretisation: implicit}
  # the controller's model knows the volts-to-flow scale (plant.valve.flow_scale 0.1): the psi
  # polynomials of config.PLANT_DEFAULTS times 0.1 (`research/twin-table --model-knows-scale`).
  # Without it the model's input gain is 10 times the plant's and the loop barely moves
  # (sigma ~ 40 mm, docs/bench_twin.md).
  model:
    psi_plus: [-1.4579792314360335e-31, 2.6014001735092323e-25, -1.8035953344294996e-19, 5.734009783600964e-14, -8.311349484453076e-09, 0.001915318911257092]
    psi_minus: [8.508654124852792e-32, -1.8326419778185164e-25, 1.5211174401527206e-19, -6.081583102202712e-14, 1.3914788351421264e-08, -0.0008740230327859086]
  # The setting that meets issue 12's target here is the overlay configs/twin-tuned.yaml
  # (`--config configs/twin.yaml --config configs/twin-tuned.yaml`, i.e. configs/sim.yaml;
  # docs/bench_twin.md, "The main job"). The former tuned setting
  # (docs/bench_twin.md, "After", "Tuned"; the HIL's twin ran it until 2026-12-18): no fault in the 8
  # cases, up to 1.6 mm after tF, TV 570-2170 V in 10 s. To run it:
  #   --set controller.observer.k1=200 --set controller.observer.k2=200 --set controller.estimator=kalman
  #   --set controller.kalman.q_pneumatic=1.0e7 --set 'controller.tracking_q=[1.0e7, 1.0e5, 1.0e4]'
  #   --set 'controller.compensation={valve_offset: 0.03, valve_dead_zone: 0.02, coulomb_friction: 60.0,
  #          static_friction: 90.0, stribeck_velocity: 0.01}'
reference: {kind: sine, amplitude: 0.04, omega: 1.0}
disturbance:
  - {kind: sine, amplitude: 500.0, omega: 0.5}   # F_ext = 500 sin(0.5 t), N
sensors:
  ideal: false
  position_resolution: 1.0e-6   # m
  pressure_noise: 300.0         # Pa (standard deviation)
  seed: 0
  position_offset: 0.0          # m: a zeroed encoder (an offset is one-for-one in the error)
  pressure_offset: 0.0          # Pa
limits: {u_max: 10.0}
plant:
  # friction of the 80 mm cylinder's seals, on top of eq. (1)'s viscous b_v = 50 N s/m
  coulomb_friction: 60.0        # N  (2.2 % of the 2720 N full force)
  static_friction: 90.0         # N  breakaway, the Stribeck peak (1.5 x Coulomb)
  stribeck_velocity: 0.01       # m/s
  valve:
    flow_scale: 0.1             # u of the flow polynomials normalised: +-1 for +-10 V (docs/control.md)
    bandwidth_hz: 60.0          # second-order spool dynamics
    damping: 0.7
    dead_zone: 0.02             # V, symmetric (0.2 % of 10 V)
    offset: 0.03                # V, null offset (0.3 % of 10 V)
  start: equilibrium            # at rest under F_ext(0), pressures balancing it
sim:
  substeps: 4
  delay_cycles: {command: 1, measurement: 1}   # one loop period each way (CAN frames)
record:
  path: runs/twin.mcap

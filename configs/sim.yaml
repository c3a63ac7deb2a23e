# epneu-rt's main job (the README's): plant-in-the-loop on the bench twin (issue 12). The paper's
# scenario (sine reference 0.04 m, F_ext = 500 sin 0.5t, tF = 2 s) on a plant with the bench's
# non-idealities: dry friction with a Stribeck peak, a 60 Hz servo-valve spool with dead band and
# null offset, the volts-to-flow scale, one loop period of link delay each way. Every plant value
# is justified in docs/bench_twin.md ("The twin's values"). It is configs/twin.yaml (the twin with
# the paper's gains) merged with configs/twin-tuned.yaml (the controller that holds on it);
# tests/test_twin.py checks that the three stay one (and tests/test_twin_control.py its 8 cases).
# The idealised plant of the paper's figures: configs/ideal.yaml (the embedded default).
# Every key not written here takes its default (epneu_rt/config.py; `epneu-run --print-config`).
hal:
  backend: sim
loop:
  rate_hz: 1000
  mode: realtime          # `--fast` runs it in simulated time
  duration: 10.0
  # The simulated plant cannot be hurt by a late cycle, and this kind of VM stalls for 10-20 ms
  # now and then: count overruns here instead of latching a fault (the default, and
  # configs/bench.yaml, keep `fault`).
  overrun_policy: count
controller:
  kind: ismc
  tf: 2.0
  # The controller that holds issue 12's target on this plant: configs/twin-tuned.yaml's setting
  # (docs/bench_twin.md, "The main job"), written out here so the main job is one file. The
  # idealised plant and the paper's own gains: configs/ideal.yaml.
  q: [1.000000e+00, 1.000000e+00, 1.000000e+00]       # the paper's Q = I for the nominal design
  tracking_q: [1.000000e+08, 1.778279e+07, 1.199290e+03]
  psi_form: estimated_acceleration
  estimator: kalman
  kalman: {q_force_rate: 1.279276e+08, r_position: 1.344176e-06, r_pressure: 3.841020e+01, q_pneumatic: 2.524429e+08}
  differentiator: {L: 10.0}
  observer: {k1: 3.564103e+02, k2: 3.772234e+02, G: [0.0, 0.0, 1.0], rho: 40.0, discretisation: implicit}
  # valve and friction compensation, as the search set it (not the twin's true values: on a real
  # bench, epneu-calibrate measures them, docs/calibration.md)
  compensation:
    valve_offset: 1.741400e-02
    valve_dead_zone: 2.615159e-02
    coulomb_friction: 4.786809e+01
    static_friction: 5.831167e+01
    stribeck_velocity: 2.891377e-03
    friction_smoothing: 1.439455e-04
    friction_velocity: reference
  # the controller's model knows the volts-to-flow scale (plant.valve.flow_scale 0.1): the psi
  # polynomials of config.PLANT_DEFAULTS times 0.1 (docs/control.md, "Volts to flow")
  model:
    psi_plus: [-1.4579792314360335e-31, 2.6014001735092323e-25, -1.8035953344294996e-19, 5.734009783600964e-14, -8.311349484453076e-09, 0.001915318911257092]
    psi_minus: [8.508654124852792e-32, -1.8326419778185164e-25, 1.5211174401527206e-19, -6.081583102202712e-14, 1.3914788351421264e-08, -0.0008740230327859086]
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
  path: runs/sim.mcap

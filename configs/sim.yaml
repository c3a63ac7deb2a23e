# epneu-rt's main job (the README's): the paper's whole experiment on the bench twin (issues 12,
# 24, 27). The paper's scenario (sine reference 0.04 m, F_ext,ref = 500 sin 0.5t, tF = 2 s) on a
# plant with the bench's non-idealities: dry friction with a Stribeck peak, a 60 Hz servo-valve
# spool with dead band and null offset, the volts-to-flow scale, one loop period of link delay
# each way, and the perturbation actuator commanded by the daemon (plant.load_actuator
# pid_cylinder: a cylinder under its vendor PID, F_ext lags and misses its reference, its rod adds
# 0.6 kg and 15 N of seals). Every plant value is justified in docs/bench_twin.md ("The twin's
# values") and docs/load_actuator.md. The controller is issue 24's force cascade with what a
# user of this bench has (docs/bench_twin.md, "The main job"; docs/control.md, "With the load
# actuator"; the notch at the load cylinder's mode: "Round 6c"). It is configs/twin.yaml + twin-tuned.yaml + twin-load.yaml + twin-cascade.yaml +
# twin-load-cascade.yaml merged, written out as one file; tests/test_twin.py checks that they
# stay one. The former main job (setting G, ismc, the
# exact F_ext): configs/twin.yaml + configs/twin-tuned.yaml. The idealised plant of the paper's
# figures: configs/ideal.yaml (the embedded default).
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
  kind: force_cascade
  tf: 2.0
  # A position loop over a pressure-difference (force) loop that keeps the chambers' air spring,
  # the paper's nominal trajectory (Q = I, delta(t)) as the desired motion, the Kalman's
  # force-level disturbance estimate, the seals' friction flip fed forward at a reversal of the
  # reference velocity while the piston sticks (docs/control.md, "The force cascade").
  cascade:
    # the poles placed for the main chambers' air spring at arming (cascade_gains); the loop
    # analysis with the load cylinder (research/loaded_loop.py) and what its remedies cost:
    # docs/control.md, "With the load actuator"
    force_bandwidth_hz: 15.0      # below rule 2's 19.7 Hz for 45 deg (docs/control.md)
    position_pole_hz: 7.0
    mode_damping: 0.3
    force_integral_hz: 0.0
    air_spring: keep
    stick_velocity: 0.002         # m/s: twice the estimate's noise at rest
    flip_target: last_slide       # the load the last slide saw, stepped by the breakaway
    # a notch on the force error at the carriage's mode on both air springs,
    # sqrt((K_air + K_L)/M)/2 pi = sqrt((71.7 + 71.5 kN/m)/4 kg)/2 pi (the load cylinder's data);
    # width and depth from the family's sensitivity peak (docs/control.md, "Round 6c")
    notch_hz: 30.1
    notch_width: 1.2
    notch_depth: 0.35
  q: [1.000000e+00, 1.000000e+00, 1.000000e+00]       # the paper's Q = I for the nominal design
  estimator: kalman
  # r_pressure: the sensors' real noise (300 Pa); the rest as setting G's search left them
  kalman: {q_force_rate: 1.279276e+08, r_position: 1.344176e-06, r_pressure: 300.0, q_pneumatic: 2.524429e+08}
  # ismc's and ism_sign's keys (setting G's; the cascade does not read them): [18] on the same
  # file is `--set controller.kind=ism_sign` (research/control-targets)
  tracking_q: [1.000000e+08, 1.778279e+07, 1.199290e+03]
  psi_form: estimated_acceleration
  differentiator: {L: 10.0}
  observer: {k1: 3.564103e+02, k2: 3.772234e+02, G: [0.0, 0.0, 1.0], rho: 40.0, discretisation: implicit}
  # the friction as epneu-calibrate measures it on this bench with the load actuator attached
  # (`epneu-calibrate --config configs/sim.yaml --set disturbance=[] --fast --friction`: the load's
  # seals and its PID's drag come in; not the twin's true values); no valve compensation (the
  # cascade refuses one). stribeck_velocity and friction_smoothing, which epneu-calibrate does
  # not identify, as setting G's search left them; friction_velocity: the reversal the flip follows
  compensation:
    valve_offset: 0.0
    valve_dead_zone: 0.0
    coulomb_friction: 109.91
    static_friction: 104.87
    stribeck_velocity: 2.891377e-03
    friction_smoothing: 1.439455e-04
    friction_velocity: reference
  # the controller's model: the carriage plus the load cylinder's rod (3.4 + 0.6 kg, the load
  # cylinder's data; epneu-calibrate does not measure the mass), and the volts-to-flow scale
  # (plant.valve.flow_scale 0.1): the psi polynomials of config.PLANT_DEFAULTS times 0.1
  # (docs/control.md, "Volts to flow")
  model:
    mass: 4.0
    psi_plus: [-1.4579792314360335e-31, 2.6014001735092323e-25, -1.8035953344294996e-19, 5.734009783600964e-14, -8.311349484453076e-09, 0.001915318911257092]
    psi_minus: [8.508654124852792e-32, -1.8326419778185164e-25, 1.5211174401527206e-19, -6.081583102202712e-14, 1.3914788351421264e-08, -0.0008740230327859086]
reference: {kind: sine, amplitude: 0.04, omega: 1.0}
disturbance:
  - {kind: sine, amplitude: 500.0, omega: 0.5}   # F_ext,ref = 500 sin(0.5 t), N: the load's reference
load:
  enabled: true                 # the daemon commands the load: F_ext,ref = the disturbance section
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
  # the perturbation actuator: a cylinder under its vendor's PID (docs/load_actuator.md)
  load_actuator: {kind: pid_cylinder}
sim:
  substeps: 4
  delay_cycles: {command: 1, measurement: 1}   # one loop period each way (CAN frames)
record:
  path: runs/sim.mcap

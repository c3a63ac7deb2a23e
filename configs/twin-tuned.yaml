# The controller that holds issue 12's target on the bench twin (item 2), as an overlay to merge
# over configs/twin.yaml (configs/sim.yaml, the main job, is that merge written out) or over a
# bench file with a calibration:
#   epneu-run --config configs/twin.yaml --config configs/twin-tuned.yaml [--fast]
# Setting "G" of the measured search (docs/bench_twin.md, "The main job"): the paper's Q = I for
# the nominal design, and the objective the worst over the twin's 8 cases and the same 8 with a
# 100 ms stall of the loop at t = 3 s (item 4: back within 0.5 mm 1 s after it). On the twin's
# 8 cases: worst sup |sigma| after tF 0.492 mm, worst |sigma(tF)| 0.492 mm, no fault, max |u|
# 5.1 V, TV(u) 1880-3105 V in 10 s (tests/test_twin_control.py). What it costs:
# * the margin is thin: 0.008 mm under the target at constant tF = 4 s, and neighbouring plants
#   (+-10 N of friction, a 40 Hz valve) and other noise seeds are measured in the doc;
# * its command is busy: TV(u) 2.6-3.1 times [18]'s (`kind: ism_sign` with the same estimator and
#   compensation on the same twin: 686-1044 V, and 0.94-3.79 mm after tF).
# Its compensation is the search's, not the twin's true values (48/58 N, 17/26 mV): calibrate a
# real bench (epneu-calibrate) and search again rather than copy these numbers.
controller:
  q: [1.000000e+00, 1.000000e+00, 1.000000e+00]
  tracking_q: [1.000000e+08, 1.778279e+07, 1.199290e+03]
  psi_form: estimated_acceleration
  estimator: kalman
  kalman: {q_force_rate: 1.279276e+08, r_position: 1.344176e-06, r_pressure: 3.841020e+01, q_pneumatic: 2.524429e+08}
  observer: {k1: 3.564103e+02, k2: 3.772234e+02, discretisation: implicit}
  compensation:
    valve_offset: 1.741400e-02
    valve_dead_zone: 2.615159e-02
    coulomb_friction: 4.786809e+01
    static_friction: 5.831167e+01
    stribeck_velocity: 2.891377e-03
    friction_smoothing: 1.439455e-04
    friction_velocity: reference

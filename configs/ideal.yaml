# The idealised plant (issue 12): eq. (1) as in the paper, no friction beyond b_v, an ideal valve,
# no link delay, calibrated sensors. Today this is configs/sim.yaml (the embedded default) word for
# word; configs/twin.yaml is the bench twin (docs/bench_twin.md).
# Every key not written here takes its default (epneu_rt/config/schema.py; `epneu-run --print-config`).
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
  q: [1.0, 1.0, 1.0]                   # the paper's Q = I for the nominal (predefined-time) design
  tracking_q: [1.0e6, 1.0e4, 1.0e2]    # 2-DOF tracking gain around the nominal trajectory
  psi_form: estimated_acceleration     # Psi's friction term from the estimated acceleration
  estimator: auto                      # Levant differentiator on the position (sensors are not ideal)
  differentiator: {L: 10.0}
  observer: {k1: 100.0, k2: 100.0, G: [0.0, 0.0, 1.0], rho: 40.0, discretisation: implicit}
reference: {kind: sine, amplitude: 0.04, omega: 1.0}
disturbance:
  - {kind: sine, amplitude: 500.0, omega: 0.5}   # F_ext = 500 sin(0.5 t), N
sensors:
  ideal: false
  position_resolution: 1.0e-6   # m
  pressure_noise: 300.0         # Pa (standard deviation)
  seed: 0
limits: {u_max: 10.0}
record:
  path: runs/ideal.mcap

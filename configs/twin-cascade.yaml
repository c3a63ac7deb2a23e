# Issue 24's force cascade on the bench twin, as an overlay to merge over the main job:
#   epneu-run --config configs/sim.yaml --config configs/twin-cascade.yaml [--fast]
# A position loop over a pressure-difference (force) loop that keeps the chambers' air spring,
# the paper's nominal trajectory (Q = I, delta(t)) as the desired motion, the Kalman's
# force-level disturbance estimate; no friction or valve compensation (docs/control.md, "The
# force cascade"). Measured against configs/sim.yaml's ismc (setting G) in that section: a
# quiet command (TV(u) 261-631 V against G's 1878-3105 V) and stiffer against loads, but
# 0.52-0.89 mm after tF in the 8 cases (G: 0.39-0.49 mm): the main job keeps G.
controller:
  kind: force_cascade
  cascade: {force_bandwidth_hz: 15.0, position_pole_hz: 7.0, mode_damping: 0.3, force_integral_hz: 0.0, air_spring: keep}
  # the sensors' real noise (sim.yaml's 38.4 Pa was searched for G's observer)
  kalman: {r_pressure: 300.0}
  compensation: {valve_offset: 0.0, valve_dead_zone: 0.0, coulomb_friction: 0.0, static_friction: 0.0}

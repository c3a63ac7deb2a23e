# Issue 24's stall check on the main job: the loop stalled for 5, 10 and 20 ms at 3.0, 3.6 and
# 5.5 s (`sim.faults` kind stall: in simulated time the loop's clock skips the cycles and the
# valves hold the last command), with the supervisor on (must not fault) and off (must not
# reach the stroke end). Target: sup after tF <= 0.5 mm.
#
#     epneu-sweep specs/stalls.yaml              # -> runs/sweeps/stalls/
name: stalls
description: simulated stalls 5/10/20 ms at 3.0/3.6/5.5 s on the main job, supervisor on and off
base: ../configs/sim.yaml
grid:
  sim.faults:
    5ms_at_3.0: [{kind: stall, start: 3.0, duration: 0.005}]
    5ms_at_3.6: [{kind: stall, start: 3.6, duration: 0.005}]
    5ms_at_5.5: [{kind: stall, start: 5.5, duration: 0.005}]
    10ms_at_3.0: [{kind: stall, start: 3.0, duration: 0.010}]
    10ms_at_3.6: [{kind: stall, start: 3.6, duration: 0.010}]
    10ms_at_5.5: [{kind: stall, start: 5.5, duration: 0.010}]
    20ms_at_3.0: [{kind: stall, start: 3.0, duration: 0.020}]
    20ms_at_3.6: [{kind: stall, start: 3.6, duration: 0.020}]
    20ms_at_5.5: [{kind: stall, start: 5.5, duration: 0.020}]
  safety.enabled: [true, false]
collect:
  - {key: tracking.max_abs_sigma_after_tf, label: "sup after tF mm", scale: 1000, format: ".3f"}
  - {key: timing.overruns, label: "overruns"}
  - {key: backend.end_stop_hit, label: "end stop"}
bounds:
  - tracking.max_abs_sigma_after_tf <= 5e-4
report:
  metric: tracking.max_abs_sigma_after_tf
  heatmap: [safety.enabled, sim.faults]

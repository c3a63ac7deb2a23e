# Overlay: the paper's whole experiment on the twin, the load commanded by the daemon (issue 27).
# Part of configs/sim.yaml, the main job, since issue 27 item 3 (merged over it: no change).
# Over the former main job, setting G on the exact F_ext:
#   epneu-run --config configs/twin.yaml --config configs/twin-tuned.yaml --config configs/twin-load.yaml
# The perturbation actuator is a cylinder under its vendor's PID (plant.load_actuator
# pid_cylinder): F_ext lags and misses F_ext,ref, its rod adds 0.6 kg and 15 N of seal friction
# to the carriage (docs/load_actuator.md, "The load actuator"). The daemon commands it: the
# disturbance section is the load's reference from the experiment's t = 0, 0 N in every safe
# state. Setting G, searched on the exact F_ext, misses issue 12's 0.5 mm with it by 16-89 um in
# 3 of the 8 cases (docs/load_actuator.md); the main job's force cascade meets all 8.
plant:
  load_actuator: {kind: pid_cylinder}
load:
  enabled: true                 # the daemon commands the load: F_ext,ref = the disturbance section

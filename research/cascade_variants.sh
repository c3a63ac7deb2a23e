#!/bin/sh
# The force cascade's variants of docs/control.md ("The force cascade", "What was tried"):
# configs/sim.yaml + configs/twin-cascade.yaml with one change each, sine tF = 2 s and
# constant tF = 4 s (research/cascade_probe.py: the daemon's loop in simulated time).
cd "$(dirname "$0")/.." || exit 1
PY=${PY:-.venv/bin/python}
for v in "controller.cascade.force_bandwidth_hz=15.0" \
         "plant.static_friction=60.0" \
         "controller.cascade.air_spring=cancel" \
         "controller.cascade.force_bandwidth_hz=10.0" \
         "controller.cascade.force_bandwidth_hz=20.0" \
         "controller.cascade.position_pole_hz=4.0" \
         "controller.cascade.mode_damping=0.45" \
         "controller.cascade.force_integral_hz=2.0" \
         "controller.cascade.predict_s=0.004"; do
    echo "== $v"
    "$PY" research/cascade_probe.py --only quick --config configs/twin-cascade.yaml --set "$v" | tail -2
done

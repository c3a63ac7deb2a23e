"""The per-cycle record: field names, units and flag bits, shared by the loop,
the MCAP writer, the report and the tests. One tuple per cycle, in this order.
"""
from __future__ import annotations

#: (name, JSON type, description with unit)
CYCLE_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("t", "number", "loop time, s"),
    ("seq", "integer", "sensor sample sequence number"),
    ("y", "number", "measured position, m"),
    ("y_true", "number", "simulated plant's true position, m (NaN on hardware)"),
    ("y_ref", "number", "reference position, m"),
    ("sigma", "number", "tracking error y - y_ref as used by the controller, m"),
    ("sigma_dot", "number", "estimated d(sigma)/dt, m/s"),
    ("sigma_ddot", "number", "estimated d2(sigma)/dt2, m/s^2"),
    ("v_hat", "number", "velocity used by the controller, m/s"),
    ("p_P", "number", "chamber P pressure, Pa absolute"),
    ("p_N", "number", "chamber N pressure, Pa absolute"),
    ("u", "number", "control after saturation, V"),
    ("u_P", "number", "command to servo-distributor P, V"),
    ("u_N", "number", "command to servo-distributor N, V"),
    ("u_n", "number", "nominal (predefined-time LQ) part of u-bar, m/s^3"),
    ("u_d", "number", "disturbance-rejection part of u-bar, m/s^3"),
    ("delta_hat", "number", "observer's estimate of the jerk disturbance, m/s^3"),
    ("sigma_star", "number", "nominal trajectory sigma*(t), m"),
    ("flags", "integer", "bit mask, see FLAG_*"),
    ("compute_us", "number", "read-to-write compute time of this cycle, us"),
    ("wakeup_us", "number", "wake-up latency after the deadline, us"),
)
FIELD_NAMES = tuple(f[0] for f in CYCLE_FIELDS)
#: ROS 2 primitive type of each field in the binary (ros2msg/CDR) cycle message; float64 unless named
CYCLE_TYPES: dict[str, str] = {name: {"seq": "int64", "flags": "uint32"}.get(name, "float64")
                               for name in FIELD_NAMES}
#: the field's name in the ROS 2 message where it differs: ROS 2 field names are lower case
#: (``[a-z][a-z0-9_]*``), and ``u_n`` is already the nominal part
CYCLE_MSG_NAMES: dict[str, str] = {"p_P": "p_p", "p_N": "p_n", "u_P": "u_cmd_p", "u_N": "u_cmd_n"}
FIELD_INDEX = {name: i for i, name in enumerate(FIELD_NAMES)}

FLAG_SATURATED = 1      # |u| hit limits.u_max
FLAG_OVERRUN = 2        # this cycle started after its deadline had passed by more than a period
FLAG_STALE = 4          # no new sensor sample this cycle
FLAG_FAULTED = 8        # supervisor latched a fault; outputs at the safe value
FLAG_AFTER_TF = 16      # t > tF: nominal part is the plain LQ feedback
FLAG_SAFE_STOP = 32     # not a control cycle: the final safe write after the last cycle (u_P = u_N =
                        # safety.safe_voltage, u = 0; no new sample: the last one repeated, also
                        # flagged stale); the log's last row after a stop (duration end, signal,
                        # fault exit)
FLAG_NAMES = {FLAG_SATURATED: "saturated", FLAG_OVERRUN: "overrun", FLAG_STALE: "stale",
              FLAG_FAULTED: "faulted", FLAG_AFTER_TF: "after_tf", FLAG_SAFE_STOP: "safe_stop"}

CYCLE_TOPIC = "/epneu/cycle"
FAULT_TOPIC = "/epneu/fault"

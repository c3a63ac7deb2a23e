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
    ("delta_hat", "number", "observer's estimate of the jerk disturbance, m/s^3 (ism_sign: -u_d)"),
    ("sigma_star", "number", "nominal trajectory sigma*(t), m"),
    ("flags", "integer", "bit mask, see FLAG_*"),
    ("compute_us", "number", "read-to-write compute time of this cycle, us"),
    ("wakeup_us", "number", "wake-up latency after the deadline, us"),
    ("f_ext_ref", "number", "force reference sent to the perturbation actuator F_ext,ref, N (NaN: load not commanded)"),
    ("f_ext", "number", "force the perturbation actuator applies F_ext, N: its measurement (sim: the true force); "
                        "NaN when absent"),
)
FIELD_NAMES = tuple(f[0] for f in CYCLE_FIELDS)

# --- the cycle message (MCAP file and live view) ---------------------------------------------
# The loop's row keeps every value in float64; the message stores what a log needs, in fewer
# bytes (issue 14: <= 250 MB/h at 1 kHz; docs/benchmarks.md, "Size"): the signals as float32
# (24 significant bits: 2.4 nm on a 40 mm position), nine of them rounded further to 16
# significant bits (CYCLE_SIGNIFICANT_BITS: 7.6 Pa at 5 bar, 0.15 mV at 10 V, 8 mN at 500 N, below every
# sensor's and DAC's resolution), the timing figures in whole microseconds (the
# loop's own histograms have 1 us bins), the integers last (their constant bytes compress with
# the next message's header). What is exactly derivable from the rest is not stored; the
# reader rebuilds it (epneu_rt/record/cdr.py, DERIVED):
#   t    = the message's log time (integer ns of loop time, exact for t = k T)
#   u    = u_P, or 0 in the safe state (flags faulted or safe_stop), as the loop sets it
#   u_N  = -u_P, or u_P in the safe state (both at safety.safe_voltage)
#   u_d  = -delta_hat: eq. (15) for ismc; ism_sign records its switching term's -u_d there too
#: ROS 2 primitive type of each field the cycle message stores, in message order
CYCLE_TYPES: dict[str, str] = {
    **{name: "float32" for name in ("y", "y_true", "y_ref", "sigma", "sigma_dot", "sigma_ddot", "v_hat", "p_P",
                                    "p_N", "u_P", "u_n", "delta_hat", "sigma_star", "f_ext_ref", "f_ext")},
    "compute_us": "uint32", "wakeup_us": "uint32", "flags": "uint32", "seq": "int64"}
#: float32 fields stored with fewer significant bits than float32's 24 (the rest of the mantissa
#: zero, rounded to nearest even; ``# @significant_bits`` lines in the schema). 16 bits: relative
#: error <= 2^-16 = 1.5e-5, 7.6 Pa at 5 bar, 0.15 mV at 10 V - below a pressure sensor's and a
#: 16-bit DAC's step (0.3 mV on +-10 V), and far below the noise of the estimates. The low byte
#: of each is then zero: the noise the log cannot compress (issue 14: <= 250 MB/h). Positions
#: (y, y_true, y_ref, sigma_star) keep every float32 bit: the report's tracking error is
#: y_true - y_ref, tens of micrometres, and needs the nanometres float32 gives at 40 mm.
CYCLE_SIGNIFICANT_BITS: dict[str, int] = {name: 16 for name in ("sigma", "sigma_dot", "sigma_ddot", "v_hat", "p_P",
                                                                 "p_N", "u_P", "u_n", "delta_hat", "f_ext_ref", "f_ext")}
#: row fields the message does not store -> the reader's rule (epneu_rt.record.cdr.DERIVED)
CYCLE_DERIVED: dict[str, str] = {"t": "log_time", "u": "applied_u_P", "u_N": "mirrored_u_P",
                                 "u_d": "negated_delta_hat"}
#: the message's layout: ``(stored, derived)``, the ``(row field, ROS 2 type)`` pairs in message
#: order and row field -> rule
MESSAGE_LAYOUT: tuple = (tuple((n, t) for n, t in CYCLE_TYPES.items() if n not in CYCLE_DERIVED),
                         dict(CYCLE_DERIVED))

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

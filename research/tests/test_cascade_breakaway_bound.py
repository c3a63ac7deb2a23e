"""research/cascade_breakaway_bound.py: the one-breakaway model behind docs/control.md's
"Round 4" bound: a detected pulse beats none, the slip grows with the force rate at breakaway,
and a breakaway whose level is known exactly can be touched without a slip."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import cascade_breakaway_bound as bb  # noqa: E402

FC, FS, VS = 60.0, 90.0, 0.01


def test_without_a_pulse_the_air_spring_alone_takes_the_drop():
    # the drop (30 N) on the air spring (71.7 kN/m) alone: about twice its static 0.42 mm, less the friction's damping
    slip = bb.held(FC, FS, VS, bb.K_AIR0, 250.0)
    assert 0.6e-3 < slip < 0.9e-3


def test_a_detected_pulse_slips_less_and_the_slip_grows_with_the_ramp_rate():
    slow = bb.detected(FC, FS, VS, bb.K_AIR0, 250.0, 2e-6, 10.0, 1)
    fast = bb.detected(FC, FS, VS, bb.K_AIR0, 1000.0, 2e-6, 5.0, 2)
    assert slow < 0.1e-3 < fast
    assert slow < 0.2 * bb.held(FC, FS, VS, bb.K_AIR0, 250.0)


def test_a_level_known_exactly_is_touched_without_a_slip_and_an_unknown_one_is_not():
    exact = bb.predicted(FC, FS, VS, bb.K_AIR0, 1000.0, 0.0, 2.0, 4)
    unsure = bb.predicted(FC, FS, VS, bb.K_AIR0, 1000.0, 5.0, 2.0, 4)
    assert exact is not None and exact[0] < 10e-6
    assert unsure is not None and unsure[0] > 0.2e-3

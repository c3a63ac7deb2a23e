"""Loop shaping for the force cascade: a notch on the force error (issue 24 round 6c;
docs/control.md, "Round 6c: the load cylinder's mode").

With the load cylinder on the carriage the cascade's loop has a lightly damped mode near
40 Hz (its air spring adds to the chambers'; research/loaded_loop.py): the force loop's gain
there is what takes the phase margin away. A second-order notch on the force error takes the
gain out at the mode and leaves the loop below ~15 Hz as it was:

    H(s) = (s^2 + 2 depth zeta w0 s + w0^2) / (s^2 + 2 zeta w0 s + w0^2),   zeta = width / 2

w0 = 2 pi centre_hz; |H| = depth at w0, 1 at 0 and at infinity; ``width`` is the relative
bandwidth Delta f / f0 of the poles (the -3 dB width of a full notch, depth 0). Discretised
by the bilinear transform with the frequency prewarped at w0, so the discrete filter has
exactly ``depth`` at centre_hz and exactly 1 at 0 Hz and at the Nyquist frequency.

:func:`notch_coefficients` is the design (pure, tested alone: tests/test_cascade_notch.py);
:class:`NotchFilter` the filter, one ``step`` per cycle on plain floats.
"""
from __future__ import annotations

import math

from ..errors import DesignError


def notch_coefficients(centre_hz, width, depth, period):
    """(b0, b1, b2, a1, a2) of the discrete notch, y_k = b0 x_k + b1 x_{k-1} + b2 x_{k-2}
    - a1 y_{k-1} - a2 y_{k-2}: centre ``centre_hz`` (Hz, below the Nyquist frequency),
    relative width ``width`` (> 0, Delta f / f0), gain at the centre ``depth`` (0 <= depth
    < 1), ``period`` (s). Raises DesignError naming the key (controller.cascade.notch_*)."""
    if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0.0):
        raise DesignError(f"the loop period must be > 0, got {period!r}")
    nyquist = 0.5 / period
    if not (isinstance(centre_hz, (int, float)) and math.isfinite(centre_hz) and 0.0 < centre_hz < nyquist):
        raise DesignError(f"controller.cascade.notch_hz must be > 0 and below the Nyquist "
                          f"frequency {nyquist:g} Hz, got {centre_hz!r}")
    if not (isinstance(width, (int, float)) and math.isfinite(width) and 0.0 < width <= 10.0):
        raise DesignError(f"controller.cascade.notch_width must be > 0 and <= 10, got {width!r}")
    if not (isinstance(depth, (int, float)) and math.isfinite(depth) and 0.0 <= depth < 1.0):
        raise DesignError(f"controller.cascade.notch_depth must be >= 0 and < 1, got {depth!r}")
    w0 = 2.0 * math.pi * centre_hz
    # s = c (z - 1)/(z + 1) with c = w0 / tan(w0 T / 2): the centre maps onto itself
    c = w0 / math.tan(0.5 * w0 * period)
    zeta = 0.5 * width
    c2, w02 = c * c, w0 * w0
    num1 = 2.0 * depth * zeta * w0 * c
    den1 = 2.0 * zeta * w0 * c
    a0 = c2 + den1 + w02
    b0 = (c2 + num1 + w02) / a0
    b1 = 2.0 * (w02 - c2) / a0
    b2 = (c2 - num1 + w02) / a0
    a1 = 2.0 * (w02 - c2) / a0
    a2 = (c2 - den1 + w02) / a0
    return b0, b1, b2, a1, a2


def notch_response(coefficients, f_hz, period):
    """The discrete notch's complex response at ``f_hz`` (for the design's tests and the
    analysis; not on the cycle)."""
    b0, b1, b2, a1, a2 = coefficients
    z1 = complex(math.cos(2.0 * math.pi * f_hz * period), -math.sin(2.0 * math.pi * f_hz * period))
    z2 = z1 * z1
    return (b0 + b1 * z1 + b2 * z2) / (1.0 + a1 * z1 + a2 * z2)


class NotchFilter:
    """The notch of :func:`notch_coefficients` as a small object: ``step(x)`` takes this
    cycle's input and returns the filtered value (transposed direct form II, two states);
    ``reset()`` clears the states (at arming and after a stall: the samples of a gap are not
    a signal to filter)."""

    def __init__(self, coefficients):
        self.b0, self.b1, self.b2, self.a1, self.a2 = (float(c) for c in coefficients)
        self.s1 = self.s2 = 0.0

    def reset(self):
        self.s1 = self.s2 = 0.0

    def step(self, x):
        y = self.b0 * x + self.s1
        self.s1 = self.b1 * x - self.a1 * y + self.s2
        self.s2 = self.b2 * x - self.a2 * y
        return y

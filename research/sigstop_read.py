#!/usr/bin/env python3
"""Read a SIGSTOP run's log (research/sigstop_probe.sh): the stall (the cycle that woke the
latest after its deadline: the first after the stop), the excursion |y_true - y_ref| in the
0.5 s after it, and the sup from 1 s after it to the end."""
import sys

import numpy as np

from epneu_rt.record.fields import FLAG_OVERRUN
from epneu_rt.record.reader import read_cycles

log = read_cycles(sys.argv[1], ["t", "y_true", "y_ref", "flags", "wakeup_us"])
t, y, r, flags, wake = (log.data[:, i] for i in range(5))
err = np.abs(y - r)
i = int(np.argmax(wake))     # the cycle that woke latest: the one after the stop
t_stop = t[i]
after = (t >= t_stop) & (t < t_stop + 0.5)
late = t >= t_stop + 1.0
print(f"stall at loop time {t_stop:.3f} s (wake-up {wake[i] / 1e3:.1f} ms late), overrun cycles "
      f"{int(np.sum(flags.astype(int) & FLAG_OVERRUN > 0))}; excursion in 0.5 s after {err[after].max() * 1e3:.3f} mm, "
      f"sup from 1 s after {err[late].max() * 1e3:.3f} mm, faults {[f for f in log.faults]}")

"""One loop for the daemon's life (issue 28 item 2): segments switched at a cycle boundary.

In process, on the sim backend, with the daemon's own parts (its idle segment, a configured
controller, the loop's Runtime): in real time, 20 transitions asked from another thread as
serve's requests ask them, counted against the loop's deadlines; in simulated time, the
boundary's rules (the stop row, a fault carried, a switch refused while faulted) exactly.
No assert on the machine's speed: a deadline missed under load is an overrun of the loop,
told apart from a transition by the clock's own flag on the cycle after it."""
from __future__ import annotations

import sys
import threading
import time

from epneu_rt import config
from epneu_rt.assemble import build_backend, build_controller
from epneu_rt.record import fields as F
from epneu_rt.runtime.loop import Runtime
from epneu_rt.runtime.segment import Segment
from epneu_rt.serve import idle_segment

BASE = {
    # real time on a shared machine: count overruns (a late cycle cannot hurt the simulated plant)
    "loop": {"mode": "realtime", "overrun_policy": "count", "priority": 0, "lock_memory": False, "duration": 1.0},
    "reference": {"kind": "constant", "value": 0.0},
    "disturbance": [],
    "record": {"enabled": False},
}
T, SEQ, FLAGS = 0, 1, 18      # fields of a recorded row (epneu_rt.record.fields.FIELD_NAMES)


class ListRecorder:
    """An experiment's rows and faults in lists, in order (the loop's TupleSink calls
    ``record``); ``stop_row``: it wants the row of the safe write after its last cycle."""

    stop_row = True

    def __init__(self):
        self.rows, self.faults = [], []

    def record(self, row):
        self.rows.append(row)

    def record_fault(self, t, kind, detail):
        self.faults.append((t, kind, detail))


def _configs(**over):
    cfg = config.build(config.merge(BASE, over))
    return cfg, config.replace(cfg, {"safety": {"on_fault": "stay"}})


def _experiment(cfg, idle, m, name, duration):
    ctl = build_controller(cfg)
    design = ctl.arm(0.0, m)
    return Segment("experiment", cfg, ctl, ListRecorder(), name=name, duration=duration, exit_on_fault=True,
                   then=idle, design=design, m0=m)


def test_twenty_transitions_in_real_time_miss_no_cycle():
    cfg, idle_cfg = _configs()
    backend = build_backend(cfg)
    backend.open()
    first = idle_segment(idle_cfg)
    rt = Runtime(idle_cfg, backend, segment=first)
    segments, errors = [first], []
    n_exp, duration = 10, 0.1

    def drive():   # as serve's start requests: design on the latest idle sample, switch
        try:
            for i in range(n_exp):
                idle = segments[-1]
                deadline = time.monotonic() + 60.0
                while rt.cycles_of(idle) < 30 and time.monotonic() < deadline:
                    time.sleep(0.002)
                after = idle_segment(idle_cfg)
                exp = _experiment(cfg, after, idle.ctl.m_last, f"e{i:03d}", duration)
                assert rt.switch(exp)
                assert exp.ended.wait(60.0) and after.started.wait(60.0)
                segments.extend((exp, after))
        except BaseException as exc:
            errors.append(exc)
        finally:
            rt.request_stop("test")

    th = threading.Thread(target=drive)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)   # as the daemon: a designing thread holds the GIL 0.5 ms at a time
    th.start()
    try:
        rt.run(until_stopped=True, other_threads=True)
    finally:
        th.join(120.0)
        sys.setswitchinterval(interval)
        backend.close()
    assert not errors, errors
    assert rt.n_transitions == 2 * n_exp == len(segments) - 1
    assert [s.kind for s in segments] == ["idle"] + ["experiment", "idle"] * n_exp
    assert all(s.ran and s.ended.is_set() for s in segments) and not any(s.sup.faults for s in segments)
    period = rt.period
    n_max = int(round(duration / period))
    # the deadlines a segment owns, from the first: after a switch, its first cycle's; after an
    # experiment's duration, that duration's end (a late wake-up there is the next one's overrun)
    starts = [0] + [s.k0 if s.kind == "experiment" else prev.k0 + n_max for prev, s in zip(segments, segments[1:])]
    ends = starts[1:] + [rt.k_last + 1]
    for s, a, b in zip(segments, starts, ends):
        # every deadline of a segment's stretch ran one of its cycles or is counted as its overrun
        assert s.cycles + s.overruns == b - a, (s.name, s.k0, a, b, s.cycles, s.overruns)
    stalls = 0
    for prev, nxt in zip(segments, segments[1:]):
        if prev.kind == "idle":
            # idle -> experiment (a switch): the experiment's stretch starts at its first cycle
            # (asserted above: none of the deadlines falls between the two segments)
            rows = nxt.rec.rows
            assert rows[0][T] == 0.0                       # the experiment's own time starts at 0
            # a deadline missed at the boundary is the loop's overrun, flagged on the cycle after it
            assert nxt.missed_before == 0 or rows[0][FLAGS] & F.FLAG_OVERRUN, (prev.k0, nxt.k0, nxt.missed_before)
        else:
            # experiment -> idle (its duration): its deadlines are its duration's, cycles + overruns
            assert prev.cycles + prev.overruns == n_max, (prev.name, prev.cycles, prev.overruns)
            rows = prev.rec.rows
            assert len(rows) == prev.cycles + 1 and rows[-1][FLAGS] & F.FLAG_SAFE_STOP   # its stop row
            last_k = prev.k0 + int(round(rows[-2][T] / period))   # the loop's index of its last cycle
            assert nxt.missed_before == nxt.k0 - last_k - 1
            # a deadline missed after its last cycle is the loop's overrun, counted in one segment
            assert nxt.missed_before <= (n_max - prev.cycles) + nxt.overruns
        stalls += nxt.missed_before > 0
    assert sum(s.cycles + s.overruns for s in segments) == rt.k_last + 1
    missed = [s.missed_before for s in segments[1:]]
    print(f"\n[one loop] {rt.n_transitions} transitions: cycles missed {missed} ({stalls} at an overrun of the "
          f"loop), boundary work max {max(s.switch_us for s in segments[1:]):.0f} us, "
          f"{rt.total_cycles()} cycles, {sum(s.overruns for s in segments)} overruns (shared 2-core machine)")


def test_the_boundary_in_simulated_time_stop_row_carried_fault_and_refusal():
    # the supply fails from t = 0.2 s of the loop's time (the backend's): the experiment running
    # then latches pressure_limit and ends; the idle segment after it starts with that fault
    cfg, idle_cfg = _configs(loop={"mode": "fast"},
                             sim={"faults": [{"kind": "pressure_fail", "start": 0.2, "duration": 10.0}]})
    backend = build_backend(cfg)
    backend.open()
    first = idle_segment(idle_cfg)
    rt = Runtime(idle_cfg, backend, segment=first)
    made = {}

    def at(k):   # the loop's own thread, every 50 cycles
        if k == 100:
            made["after"] = idle_segment(idle_cfg)
            made["exp"] = _experiment(cfg, made["after"], first.ctl.m_last, "e001", 1.0)
            assert rt.switch(made["exp"])
        elif k == 400:
            made["refused"] = _experiment(cfg, idle_segment(idle_cfg), first.ctl.m_last, "e002", 1.0)
            assert rt.switch(made["refused"])
        elif k == 500:
            made["reset"] = idle_segment(idle_cfg)
            assert rt.switch(made["reset"], clears_fault=True)
        elif k == 700:
            rt.request_stop("test")

    rt.progress, rt.progress_every = at, 50
    try:
        rt.run(until_stopped=True)
    finally:
        backend.close()
    exp, after, refused, reset = made["exp"], made["after"], made["refused"], made["reset"]
    # idle -> experiment at the top of cycle 101 (the switch asked in cycle 100): no gap
    assert (first.k0, first.cycles, first.stop_reason) == (0, 101, "switch") and exp.k0 == 101
    assert exp.missed_before == 0 and exp.rec.rows[0][T] == 0.0
    # the fault ends the experiment; its stop row follows its last cycle; the idle segment after it
    # begins with the next cycle, faulted with the experiment's fault (its time, its name)
    assert exp.stop_reason == "fault" and exp.sup.fault[1] == "pressure_limit"
    assert exp.rec.rows[-1][FLAGS] & F.FLAG_SAFE_STOP and len(exp.rec.rows) == exp.cycles + 1
    assert after.k0 == exp.k0 + exp.cycles and after.missed_before == 0
    t_f, kind, detail = after.sup.fault
    assert (t_f, kind, detail["experiment"]) == (exp.sup.fault[0], "pressure_limit", "e001")
    # a new experiment is not started from a faulted segment: refused at the boundary, never run
    assert refused.refused and not refused.ran and refused.ended.is_set() and refused.cycles == 0
    assert after.stop_reason == "switch" and reset.k0 == after.k0 + after.cycles
    # a reset's segment begins although the last one was faulted; the supply is still down: its own fault
    assert reset.ran and reset.sup.fault[1] == "pressure_limit" and "experiment" not in reset.sup.fault[2]
    assert rt.n_transitions == 3 and [m for _, _, m in rt.transitions] == [0, 0, 0]
    assert rt.total_cycles() == rt.k_last + 1 == 701

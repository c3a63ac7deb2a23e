"""The loop itself: histogram percentiles, fast/realtime/sensor-frame modes, overrun accounting."""
import pytest

from epneu_rt import config
from epneu_rt.assemble import build_backend, build_controller
from epneu_rt.runtime.loop import Histogram, Runtime


def _runtime(**over):
    cfg = config.build(config.merge({"loop": {"duration": 0.5}}, over))
    return Runtime(cfg, build_backend(cfg), build_controller(cfg))


def test_histogram_percentiles():
    h = Histogram()
    for v in range(1, 1001):
        h.add(float(v))
    s = h.summary()
    assert s["p50"] == pytest.approx(500, abs=1)
    assert s["p99"] == pytest.approx(990, abs=1)
    assert s["max"] == 1000.0
    h.add(1e9)   # beyond the last bin: max is kept exactly
    assert h.summary()["max"] == 1e9
    assert Histogram().summary()["p50"] is None


def test_fast_mode_runs_exact_cycle_count():
    rt = _runtime(loop={"mode": "fast"})
    rt.arm()
    rt.run()
    assert rt.cycles == 500 and rt.overruns == 0 and rt.stop_reason == "duration"
    assert rt.timing()["wakeup_latency_us"]["max"] == 0.0


def test_realtime_mode_keeps_time_and_measures_latency():
    import time
    rt = _runtime(loop={"mode": "realtime", "duration": 0.3})
    rt.arm()
    t0 = time.monotonic()
    rt.run()
    wall = time.monotonic() - t0
    assert 0.29 <= wall < 5.0   # noisy shared machine: only that it is wall-clock paced
    tm = rt.timing()
    assert tm["cycles"] + tm["overruns"] == 300
    assert tm["wakeup_latency_us"]["p50"] is not None and tm["compute_us"]["max"] > 0


def test_sensor_frame_trigger_runs_one_cycle_per_sample():
    rt = _runtime(loop={"mode": "realtime", "trigger": "sensor_frame", "duration": 0.2})
    rt.arm()
    rt.run()
    assert rt.cycles == 200 and rt.timing()["trigger"] == "sensor_frame"


def test_request_stop_ends_the_run_safely():
    rt = _runtime(loop={"mode": "fast", "duration": 0})   # until stopped
    rt.arm()
    calls = {"n": 0}
    orig = rt.hal.read

    def read(now):
        calls["n"] += 1
        if calls["n"] == 50:
            rt.request_stop("test")
        return orig(now)

    rt.hal.read = read
    rt.run()
    assert rt.stop_reason == "test" and rt.cycles == 50   # the cycle in progress completes
    assert rt.hal._u == 0.0   # outputs left at the safe value


def test_controller_exception_latches_internal_error():
    from epneu_rt.control.controller import ISMC

    class Boom(ISMC):  # a controller whose step fails (a bug, a math domain error)
        def step(self, t, m):
            raise ZeroDivisionError("division by zero")

    rt = _runtime(loop={"mode": "fast", "duration": 0.05})
    rt.ctl = Boom.from_config(rt.cfg)
    rt.arm()
    rt.run()
    assert rt.sup.fault[1] == "internal_error"
    assert rt.cycles == 50


def test_a_fault_repeating_every_cycle_is_logged_once_a_second():
    from hal.base import HalOperationError
    rt = _runtime(loop={"mode": "fast", "duration": 3.0})
    rt.arm()

    def read(now):
        raise HalOperationError("newest sensor frame is old", kind="stale")

    rt.hal.read = read
    rt.run()
    assert rt.cycles == 3000
    assert [f[1] for f in rt.sup.faults] == ["stale"] * len(rt.sup.faults)
    assert 3 <= len(rt.sup.faults) <= 4          # at most once a second, not 3000 times
    assert rt.repeated_faults == 3000 - len(rt.sup.faults)
    assert rt.hal._u == 0.0


def test_a_backend_returning_something_else_than_a_measurement_is_a_fault_not_a_crash():
    """The compiled stages take hal.base.Measurement only: anything else is a backend error."""
    rt = _runtime(loop={"mode": "fast", "duration": 0.05})
    rt.arm()
    orig = rt.hal.read

    def read(now):
        m = orig(now)
        return (m.t, m.seq, m.position, m.p_P, m.p_N) if now >= 0.02 else m

    rt.hal.read = read
    rt.run()
    assert rt.cycles == 50
    assert rt.sup.fault[1] == "backend_error" and "not hal.base.Measurement" in rt.sup.fault[2]["error"]
    assert rt.sup.fault[0] == pytest.approx(0.02)
    assert rt.hal._u == 0.0

"""hal.base.BenchBackend's template methods, on a tiny real backend: the contract each public
method holds for every backend (order of calls, return type, finite commands, error
translation, safe state on close, counters)."""
from __future__ import annotations

import errno
import math

import pytest

from hal.base import (BenchBackend, HalConfigError, HalError, HalOperationError, HalStateError, HalTimeoutError,
                      Measurement)

SAFE = 0.5


class Boom(Exception):
    pass


class Bench(BenchBackend):
    """A bench in memory: two output voltages, a counter as the sensor. ``fail[hook]`` is an
    exception that hook raises; ``calls`` lists the hooks in the order they ran."""

    name = "memory"

    def __init__(self):
        self.out = (SAFE, SAFE)
        self.seq = 0
        self.fail = {}
        self.calls = []
        self.read_returns = None    # something else than a Measurement, when set
        self.errors_seen = []

    def _hook(self, name):
        self.calls.append(name)
        if name in self.fail:
            raise self.fail[name]

    def _open(self):
        self._hook("open")
        self.out = (SAFE, SAFE)

    def _read(self, now):
        self._hook("read")
        if self.read_returns is not None:
            return self.read_returns
        self.seq += 1
        return Measurement(now, self.seq, 0.01, 4e5, 3e5)

    def _write(self, u_P, u_N, now):
        self._hook("write")
        self.out = (u_P, u_N)

    def _safe_state(self):
        self._hook("safe_state")
        self.out = (SAFE, SAFE)

    def _close(self):
        self._hook("close")

    def _after_cycle(self, now):
        self._hook("after_cycle")

    def _stats(self):
        return {"samples": self.seq}

    def _on_error(self, err):
        self.errors_seen.append(err.kind)


@pytest.fixture
def bench():
    b = Bench()
    b.open()
    b.calls.clear()
    return b


def test_error_hierarchy():
    assert issubclass(HalConfigError, ValueError) and issubclass(HalConfigError, HalError)
    assert issubclass(HalStateError, HalOperationError)
    assert issubclass(HalTimeoutError, HalOperationError) and issubclass(HalTimeoutError, TimeoutError)
    e = HalTimeoutError("no sensor frame", kind="no_sensor")
    assert e.kind == "no_sensor" and str(e) == "no sensor frame" and e.errno is None
    assert HalOperationError("x").kind == "hal_operation" and HalConfigError("x").kind == "hal_config"


def test_calls_before_open_are_refused_without_reaching_the_backend():
    b = Bench()
    for call in (lambda: b.read(0.0), lambda: b.write(1.0, -1.0, 0.0), lambda: b.after_cycle(0.0),
                 lambda: b.wait_for_sample(0.0)):
        with pytest.raises(HalStateError) as ei:
            call()
        assert ei.value.kind == "not_open" and "before open()" in str(ei.value)
    b.safe_state()          # nothing to drive yet: no error, no hook
    b.close()               # nothing to release
    assert b.calls == [] and not b.is_open
    assert b.errors_seen == ["not_open"] * 4
    assert b.stats()["hal_errors"] == 4


def test_open_is_idempotent_and_a_failed_open_leaves_it_closed():
    b = Bench()
    b.fail["open"] = OSError(errno.ENODEV, "No such device")
    with pytest.raises(HalOperationError) as ei:
        b.open()
    assert ei.value.kind == "backend_error" and ei.value.errno == errno.ENODEV and not b.is_open
    del b.fail["open"]
    b.open()
    b.open()                # already open: the backend is not opened twice
    assert b.calls == ["open", "open"] and b.is_open
    assert b.stats()["hal_opens"] == 3


def test_read_returns_the_backends_measurement(bench):
    m = bench.read(0.25)
    assert isinstance(m, Measurement) and m.t == 0.25 and m.seq == 1


def test_read_of_something_else_than_a_measurement_is_a_backend_error(bench):
    bench.read_returns = (0.0, 1, 0.01, 4e5, 3e5)
    with pytest.raises(HalOperationError) as ei:
        bench.read(0.0)
    assert ei.value.kind == "backend_error" and "read() returned tuple, not hal.base.Measurement" in str(ei.value)
    assert bench.errors_seen == ["backend_error"]


def test_exceptions_from_hooks_become_hal_errors(bench):
    bench.fail["read"] = ZeroDivisionError("division by zero")
    with pytest.raises(HalOperationError) as ei:
        bench.read(0.0)
    err = ei.value
    assert err.kind == "backend_error" and err.errno is None
    assert "read() failed: ZeroDivisionError: division by zero" in str(err)
    assert isinstance(err.__cause__, ZeroDivisionError)

    bench.fail["write"] = OSError(errno.ENETDOWN, "Network is down")
    with pytest.raises(HalOperationError) as ei:
        bench.write(1.0, -1.0, 0.0)
    assert ei.value.errno == errno.ENETDOWN and "OSError" in str(ei.value)

    bench.fail["after_cycle"] = KeyError("plant")
    with pytest.raises(HalOperationError, match="after_cycle"):
        bench.after_cycle(0.0)

    own = HalOperationError("bus-off", kind="bus_off")     # the backend's own: passed on as is
    bench.fail["read"] = own
    with pytest.raises(HalOperationError) as ei:
        bench.read(0.0)
    assert ei.value is own
    st = bench.stats()
    assert st["hal_errors"] == 4 and st["hal_backend_errors"] == 3
    assert bench.errors_seen == ["backend_error"] * 3      # its own error it knows already


@pytest.mark.parametrize("u_P, u_N", [(math.nan, 0.0), (1.0, math.inf), (-math.inf, 1.0), (None, 0.0),
                                      ("1.0", 0.0), (10 ** 400, 0.0)])
def test_a_non_finite_command_never_reaches_the_backend_and_goes_safe(bench, u_P, u_N):
    bench.write(2.0, -2.0, 0.0)
    with pytest.raises(HalOperationError) as ei:
        bench.write(u_P, u_N, 0.001)
    assert ei.value.kind == "non_finite_command" and "non-finite command" in str(ei.value)
    assert bench.calls == ["write", "safe_state"]          # the safe value written, the bad one not
    assert bench.out == (SAFE, SAFE)
    assert bench.errors_seen == ["non_finite_command"]
    assert bench.stats()["hal_non_finite_commands"] == 1


def test_the_non_finite_kind_is_the_backends_to_name(bench):
    class NamedBench(Bench):
        non_finite_kind = "bad_command"

    b = NamedBench()
    b.open()
    with pytest.raises(HalOperationError) as ei:
        b.write(math.nan, math.nan, 0.0)
    assert ei.value.kind == "bad_command"


def test_safe_state_never_raises(bench):
    bench.fail["safe_state"] = RuntimeError("driver gone")
    bench.safe_state()
    bench.safe_state()
    assert bench.stats()["hal_safe_state_failures"] == 2 and bench.stats()["hal_safe_states"] == 2


def test_close_drives_the_safe_state_first_and_is_idempotent(bench):
    bench.write(3.0, -3.0, 0.0)
    bench.close()
    assert bench.calls == ["write", "safe_state", "close"] and bench.out == (SAFE, SAFE)
    assert not bench.is_open
    bench.close()                                          # idempotent: nothing more happens
    assert bench.calls == ["write", "safe_state", "close"]
    with pytest.raises(HalStateError):
        bench.write(1.0, -1.0, 0.0)                        # closed is closed
    assert bench.stats()["hal_closes"] == 2


def test_close_releases_even_when_the_safe_state_fails(bench):
    bench.fail["safe_state"] = OSError(errno.EIO, "I/O error")
    bench.close()                                          # does not raise out of the safe state
    assert bench.calls == ["safe_state", "close"] and not bench.is_open


def test_a_failing_release_is_a_hal_error_and_still_closed(bench):
    bench.fail["close"] = OSError(errno.EBADF, "Bad file descriptor")
    with pytest.raises(HalOperationError) as ei:
        bench.close()
    assert ei.value.errno == errno.EBADF and not bench.is_open
    bench.close()
    assert bench.calls == ["safe_state", "close"]


def test_context_manager_opens_and_closes_safely():
    with Bench() as b:
        b.write(1.0, -1.0, 0.0)
        assert b.is_open
    assert not b.is_open and b.out == (SAFE, SAFE) and b.calls[-2:] == ["safe_state", "close"]


def test_wait_for_sample_is_optional_and_returns_a_bool(bench):
    with pytest.raises(NotImplementedError, match="cannot trigger the loop on samples"):
        bench.wait_for_sample(0.0)                         # the default hook: said as is

    class Waiting(Bench):
        answer = True

        def _wait_for_sample(self, timeout):
            return self.answer

    b = Waiting()
    b.open()
    assert b.wait_for_sample(0.0) is True
    b.answer = 1                                           # not a bool: the contract says bool
    with pytest.raises(HalOperationError, match="wait_for_sample\\(\\) returned int, not bool"):
        b.wait_for_sample(0.0)


def test_stats_count_calls_and_errors_merged_with_the_backends(bench):
    for k in range(3):
        bench.read(k * 1e-3)
        bench.write(0.1, -0.1, k * 1e-3)
        bench.after_cycle(k * 1e-3)
    bench.safe_state()
    with pytest.raises(HalOperationError):
        bench.write(math.nan, 0.0, 0.0)
    bench.close()
    st = bench.stats()                                     # readable after close (the summary)
    assert st["samples"] == 3                              # the backend's own
    assert {k: v for k, v in st.items() if k.startswith("hal_")} == {
        "hal_opens": 1, "hal_reads": 3, "hal_writes": 4, "hal_safe_states": 3, "hal_closes": 1,
        "hal_after_cycles": 3, "hal_waits": 0, "hal_errors": 1, "hal_backend_errors": 0,
        "hal_non_finite_commands": 1, "hal_safe_state_failures": 0}


def test_a_backend_without_hooks_cannot_be_opened():
    class Empty(BenchBackend):
        name = "empty"

    with pytest.raises(HalOperationError, match="NotImplementedError: backend 'empty' has no _open"):
        Empty().open()


def test_the_sim_backend_gets_the_same_contract():
    """The real sim backend, on the configured world, through the template methods."""
    from epneu_rt import config
    from epneu_rt.sim.world import world_from_config
    from hal.sim import SimBackend

    b = SimBackend(world_from_config(config.build()), 1e-3)
    with pytest.raises(HalStateError):
        b.read(0.0)
    b.open()
    m = b.read(0.0)
    b.write(1.0, -1.0, 0.0)
    b.after_cycle(0.0)
    assert b.read(1e-3).seq == m.seq + 1
    with pytest.raises(HalOperationError) as ei:
        b.write(math.nan, -1.0, 1e-3)
    assert ei.value.kind == "non_finite_command" and b._u == 0.0   # the plant holds the safe value
    b.close()
    b.close()
    st = b.stats()
    assert st["commands"] == 1 and st["samples"] == 2               # the backend's own: accepted writes
    assert st["hal_writes"] == 2 and st["hal_non_finite_commands"] == 1 and st["hal_closes"] == 2

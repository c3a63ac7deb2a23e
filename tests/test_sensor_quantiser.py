"""The position quantiser of the bench's sensors (epneu_rt/sim/sensors.py ``_quantised``): the
compiled build computes ``round(y / res) * res`` with C's rint, not through a Python int; these
hold it to Python's expression bit for bit (ties to even, the sign of zero, large quotients,
an infinite one's OverflowError), compiled or pure."""
from __future__ import annotations

import math
import random

import pytest

from epneu_rt import config
from epneu_rt.sim.sensors import SensorModel
from epneu_rt.sim.world import plant_from_config


def _reader(res):
    cfg = config.load(None, [])
    plant = plant_from_config(cfg)
    plant.reset()
    sensors = SensorModel({**cfg["sensors"], "ideal": False, "position_resolution": res, "pressure_noise": 0.0})

    def reading(y):
        plant.y = y
        return sensors.sample(plant, 1).position
    return reading


def _reading(res, y):
    return _reader(res)(y)


def _same(a, b):
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


@pytest.mark.parametrize("res", [1e-6, 2.0 ** -20, 0.3e-6])
def test_the_quantised_position_is_pythons_round_bit_for_bit(res):
    rng = random.Random(7)
    ys = [(k + 0.5) * res for k in range(-6, 6)]                  # ties (exact for the power of 2)
    ys += [-0.3 * res, -0.0, 0.0, 0.3 * res, -0.5 * res, 0.5 * res, 1.5 * res, -1.5 * res]
    ys += [rng.uniform(-0.05, 0.05) for _ in range(2000)]
    ys += [1e300 * res, -1e300 * res, 2.0 ** 60 * res]           # quotients beyond 2**53
    reading = _reader(res)
    for y in ys:
        got, want = reading(y), round(y / res) * res
        assert _same(got, want), (res, y, got, want)


def test_an_infinite_quotient_raises_as_pythons_round():
    with pytest.raises(OverflowError):
        round(math.inf)
    with pytest.raises(OverflowError):
        _reading(1e-6, math.inf)

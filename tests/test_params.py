"""One parameter representation (issue 28 item 3): the control layer reads the schema's own
sections; a plain-dict configuration is read through an attribute view of the same keys."""
import numpy as np
import pytest

from epneu_rt import config
from epneu_rt.control.kalman import KalmanEstimator
from epneu_rt.control.params import section
from epneu_rt.errors import DesignError


def test_a_typed_section_is_read_as_it_is():
    c = config.defaults().controller
    assert section(c) is c


def test_a_plain_section_reads_by_attribute_nested_and_refuses_changes():
    plain = config.as_dict(config.defaults())["controller"]
    v = section(plain)
    assert v.tf == plain["tf"] and v.kalman.q_pneumatic == plain["kalman"]["q_pneumatic"]
    assert v.observer.G == [0.0, 0.0, 1.0]
    with pytest.raises(AttributeError, match="no key 'nope'"):
        v.nope
    with pytest.raises(TypeError):
        v.tf = 1.0


@pytest.mark.parametrize("sets", [[], ["controller.estimator=kalman", "sensors.ideal=false"],
                                  ["controller.kind=ism_sign"],
                                  ["controller.compensation.valve_offset=0.02",
                                   "controller.compensation.coulomb_friction=20"]])
def test_typed_and_plain_configurations_give_the_same_run_bit_for_bit(sets):
    from epneu_rt.simulate import simulate

    typed = config.build({}, sets)
    plain = config.build({}, sets, typed=False)
    a, b = simulate(typed, 0.3), simulate(plain, 0.3)
    assert a.data.shape == b.data.shape and a.data.shape[0] > 100
    assert np.array_equal(a.data, b.data, equal_nan=True)
    assert a.design == b.design


def test_the_kalman_filter_has_no_default_of_its_own():
    kw = dict(mass=3.4, friction=50.0, area=0.0045, period=1e-3, q_force_rate=1e6, r_position=1e-6,
              r_pressure=300.0)
    with pytest.raises(DesignError, match="q_pneumatic is required"):
        KalmanEstimator(**kw)
    cfg = config.defaults()
    est = KalmanEstimator(cfg)   # from the configuration: the schema's default
    assert est.q_p == cfg.controller.kalman.q_pneumatic

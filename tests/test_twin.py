

def test_arming_predicts_with_the_controllers_model_not_the_twin():
    """The arming prediction (the controller's own model) ignores the twin's effects."""
    from epneu_rt import arming

    ideal = config.load(str(ROOT / "configs/ideal.yaml"))
    tw = config.load(str(ROOT / "configs/twin.yaml"))
    tw["plant"]["valve"]["flow_scale"] = 1.0     # the one twin value the controller's model would share
    init = (0.0, 0.0, 5.0e5, 5.0e5)
    assert arming.predict(tw, init) == arming.predict(ideal, init)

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


# --- defaults written once ----------------------------------------------------------------------
def _schema_defaults() -> dict:
    """key name -> the defaults the schema gives keys of that name (every section, every kind)."""
    import typing

    from epneu_rt.config.fields import _Section

    out: dict = {}

    def models(ann):
        ann = typing.get_args(ann)[0] if typing.get_origin(ann) is typing.Annotated else ann
        if isinstance(ann, type) and issubclass(ann, _Section):
            return [ann]
        return [m for a in typing.get_args(ann) for m in models(a)]

    def walk(model, seen):
        if model in seen:
            return
        seen.add(model)
        for name, field in model.model_fields.items():
            subs = models(field.annotation)
            if subs:
                for sub in subs:
                    walk(sub, seen)
            elif not field.is_required():
                out.setdefault(name, []).append(config.as_dict(field.get_default(call_default_factory=True)))

    walk(config.Config, set())
    return out


def defaults_written_twice(folders, root=None) -> list[str]:
    """Parameter defaults, dataclass field defaults, ``.get(key, default)`` and ``DEFAULT_<KEY>``
    constants outside epneu_rt/config/ whose name is a schema key's and whose value its default."""
    import ast
    import glob
    import os

    known = _schema_defaults()

    def same(name, node):
        try:
            value = ast.literal_eval(node)
        except ValueError:
            return False
        value = list(value) if isinstance(value, tuple) else value
        # None is "not given" (controller.model's keys default to it), not a value written again
        return value is not None and any(type(value) is type(d) and value == d for d in known.get(name, ()))

    root = root or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the checkout
    hits = []
    for folder in folders:
        for path in sorted(glob.glob(os.path.join(root, folder, "**", "*.py"), recursive=True)):
            rel = os.path.relpath(path, root)
            if rel.startswith(os.path.join("epneu_rt", "config") + os.sep):
                continue
            for n in ast.walk(ast.parse(open(path).read())):
                pairs = []
                if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    pos = n.args.posonlyargs + n.args.args
                    pairs += list(zip(pos[len(pos) - len(n.args.defaults):], n.args.defaults))
                    pairs += [(a, d) for a, d in zip(n.args.kwonlyargs, n.args.kw_defaults) if d is not None]
                    pairs = [(f"{n.name}({a.arg}=...)", a.arg, d) for a, d in pairs]
                elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name) and n.value is not None:
                    pairs = [(f"field {n.target.id}", n.target.id, n.value)]
                elif (isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "get"
                      and len(n.args) == 2 and isinstance(n.args[0], ast.Constant)
                      and isinstance(n.args[0].value, str)):
                    pairs = [(f".get({n.args[0].value!r}, ...)", n.args[0].value, n.args[1])]
                elif (isinstance(n, ast.Assign) and len(n.targets) == 1 and isinstance(n.targets[0], ast.Name)
                      and n.targets[0].id.startswith("DEFAULT_")):
                    pairs = [(n.targets[0].id, n.targets[0].id[len("DEFAULT_"):].lower(), n.value)]
                hits += [f"{rel}:{node.lineno} {what}" for what, name, node in pairs if same(name, node)]
    return hits


def test_the_control_layer_writes_no_configuration_default_again():
    assert defaults_written_twice(["epneu_rt/control"]) == []


#: what the scan still finds in epneu_rt/ and hal/, each with why: the exact list, so that a new
#: default written again fails, and so does one removed without crossing it off here
STILL_WRITTEN_TWICE = {
    # epneu-ctl is a client that reads no configuration (no pydantic at its start); its
    # --socket default mirrors serve.socket's, checked equal by test_ctl_socket_default_is_the_schemas
    "epneu_rt/ctl.py DEFAULT_SOCKET",
    # the recorder's constructor: keyword defaults the record layer's own tests, the HIL check's
    # test (tests/test_hil_check.py, another branch's) and scripts/bench-sim lean on; the session
    # passes every record.* key (epneu_rt/session.py). Not yet required
    "epneu_rt/record/recorder.py __init__(queue_size=...)",
    "epneu_rt/record/recorder.py __init__(chunk_size=...)",
    "epneu_rt/record/recorder.py __init__(rotate_mb=...)",
    "epneu_rt/record/recorder.py __init__(rotate_s=...)",
    # a sweep file's own schema (draws.seed), not the run configuration's sensors.seed
    "epneu_rt/sweep/schema.py field seed",
}


def test_defaults_are_written_once_in_epneu_rt_and_hal():
    found = {" ".join([h.split(" ", 1)[0].rsplit(":", 1)[0], h.split(" ", 1)[1]])
             for h in defaults_written_twice(["epneu_rt", "hal"])}
    assert sorted(found - STILL_WRITTEN_TWICE) == [], "written again"
    assert sorted(STILL_WRITTEN_TWICE - found) == [], "no longer found: cross it off STILL_WRITTEN_TWICE"


def test_ctl_socket_default_is_the_schemas():
    from epneu_rt import ctl

    assert ctl.DEFAULT_SOCKET == config.defaults().serve.socket


def test_the_defaults_scan_finds_a_default_written_again(tmp_path):
    """The scan itself: schema defaults written again are found, other values are not."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "m.py").write_text(
        "DEFAULT_Q_PNEUMATIC = 1.0e5\n"
        "def f(rate_hz=1000.0, other=3, v_max=2.0):\n"
        "    return d.get('stroke_margin', 0.002)\n")
    hits = defaults_written_twice(["pkg"], root=str(tmp_path))
    assert [h.split(" ", 1)[1] for h in hits] == ["DEFAULT_Q_PNEUMATIC", "f(rate_hz=...)",
                                                  ".get('stroke_margin', ...)"]

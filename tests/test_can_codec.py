"""The compiled frame layout (hal/can_codec.py) agrees with cantools on every frame."""
from __future__ import annotations

import math
import os
import random

import cantools
import pytest

from hal import can_codec

DBC = os.path.join(os.path.dirname(__file__), "..", "hal", "epneu.dbc")


@pytest.fixture(scope="module")
def layout():
    return can_codec.load(DBC)


def test_dbc_has_the_daemons_frames(layout):
    for name in (can_codec.CMD_P, can_codec.CMD_N, can_codec.SENSORS, can_codec.STATUS):
        assert name in layout.messages
    assert layout[can_codec.CMD_P].signal_names == ("voltage", "counter", "sample_counter", "safe")
    assert layout[can_codec.SENSORS].signal_names == ("position", "p_P", "p_N", "counter")
    assert all(c.length <= 8 for c in layout.messages.values())
    # status value tables match the codes the backend sends
    st = layout.db.get_message_by_name(can_codec.STATUS)
    faults = {int(k): str(v) for k, v in st.get_signal_by_name("fault").choices.items()}
    for kind, code in can_codec.FAULT_CODES.items():
        assert faults[code] == kind.upper()


def _random_values(codec, rng):
    """Physical values inside each signal's range, on and off the raw grid."""
    out = []
    for s in codec.signals:
        raw = rng.randint(s.raw_min, s.raw_max)
        if s.kind == "identity":
            out.append(raw)
        else:
            jitter = rng.choice((0.0, rng.uniform(-0.49, 0.49)))
            v = (raw + jitter) * s.scale + s.offset
            lo = s.raw_min * s.scale + s.offset
            hi = s.raw_max * s.scale + s.offset
            out.append(min(max(v, lo), hi))
    return out


@pytest.mark.parametrize("name", [can_codec.CMD_P, can_codec.CMD_N, can_codec.SENSORS, can_codec.STATUS])
def test_encode_agrees_with_cantools(layout, name):
    rng = random.Random(name)
    codec = layout[name]
    msg = layout.db.get_message_by_name(name)
    for _ in range(3000):
        vals = _random_values(codec, rng)
        assert codec.encode(*vals) == msg.encode(dict(zip(codec.signal_names, vals))), vals


@pytest.mark.parametrize("name", [can_codec.CMD_P, can_codec.CMD_N, can_codec.SENSORS, can_codec.STATUS])
def test_decode_agrees_with_cantools_on_any_payload(layout, name):
    rng = random.Random(name + "dec")
    codec = layout[name]
    msg = layout.db.get_message_by_name(name)
    for _ in range(3000):
        data = bytes(rng.getrandbits(8) for _ in range(codec.length))
        ours = codec.decode(data)
        theirs = msg.decode(data, decode_choices=False, scaling=True)
        assert ours == tuple(theirs[n] for n in codec.signal_names), data.hex()
        assert [type(x) for x in ours] == [type(theirs[n]) for n in codec.signal_names]


def test_every_voltage_frame_round_trips(layout):
    """All 20001 voltage codes (-10 V ... 10 V in mV): both encoders agree, decode inverts."""
    codec = layout[can_codec.CMD_P]
    msg = layout.db.get_message_by_name(can_codec.CMD_P)
    for raw in range(-10000, 10001):
        v = raw * 0.001
        data = codec.encode(v, raw & 0xFF, (raw >> 3) & 0xFF, raw & 1)
        assert data == msg.encode({"voltage": v, "counter": raw & 0xFF,
                                   "sample_counter": (raw >> 3) & 0xFF, "safe": raw & 1})
        back = codec.decode(data)
        assert back[0] == pytest.approx(v, abs=1e-12) and back[1:] == (raw & 0xFF, (raw >> 3) & 0xFF, raw & 1)


def test_sensor_edges_round_trip(layout):
    codec = layout[can_codec.SENSORS]
    for pos in (-0.8388608, -0.072, -1e-7, 0.0, 1e-7, 0.072, 0.8388607):
        for p in (0, 20, 1.0e5, 7.0e5, 1310700):
            for c in (0, 1, 254, 255):
                y, pp, pn, cc = codec.decode(codec.encode(pos, p, p, c))
                assert y == pytest.approx(pos, abs=0.5e-7) and pp == pytest.approx(p, abs=10)
                assert pn == pp and cc == c


def test_encode_clamps_out_of_range_and_rejects_nan(layout):
    codec = layout[can_codec.CMD_P]
    assert codec.decode(codec.encode(25.0, 0, 0, 0))[0] == pytest.approx(10.0)
    assert codec.decode(codec.encode(-1e9, 0, 0, 0))[0] == pytest.approx(-10.0)
    assert codec.decode(codec.encode(1.0, 300, -5, 7))[1:] == (255, 0, 1)
    sensors = layout[can_codec.SENSORS]
    assert sensors.decode(sensors.encode(0.0, -5.0, 2.0e6, 0))[1:3] == (0, 1310700)
    with pytest.raises(ValueError):
        codec.encode(math.nan, 0, 0, 0)
    with pytest.raises(OverflowError):
        codec.encode(math.inf, 0, 0, 0)


def test_dict_helpers(layout):
    codec = layout[can_codec.STATUS]
    vals = {"state": 3, "counter": 9, "fault": 1, "tx_failures": 2, "bad_frames": 0,
            "error_frames": 4, "cycles": 65535}
    assert codec.decode_dict(codec.encode_dict(vals)) == vals
    with pytest.raises(can_codec.CodecError, match="no signal"):
        codec.index("nope")
    with pytest.raises(can_codec.CodecError, match="no message"):
        layout["NOPE"]


def test_unsupported_dbc_is_refused_at_load(tmp_path):
    text = open(DBC, encoding="ascii").read().replace("SG_ voltage : 0|16@1-", "SG_ voltage : 7|16@0-", 1)
    p = tmp_path / "motorola.dbc"
    p.write_text(text)
    cantools.database.load_file(str(p))  # valid DBC ...
    with pytest.raises(can_codec.CodecError, match="little-endian"):
        can_codec.load(str(p))  # ... that the compiled layout refuses
    with pytest.raises(can_codec.CodecError, match="cannot load"):
        can_codec.load(str(tmp_path / "missing.dbc"))

"""The live view's datagrams (epneu_rt/record/datagrams.py) through both of their ends: an
experiment writer's Forward sends over a real unix datagram socket to a real Bridge (its
Foxglove server on a free port), which reads them with the same module."""
import math
import socket

from epneu_rt.record import datagrams
from epneu_rt.record.bridge import Bridge
from epneu_rt.record.live import Forward


def test_the_format_round_trips_and_splits_cycles_by_the_datagram_bound():
    payloads, times = [bytes([i % 251]) * 172 for i in range(500)], [1000 * i for i in range(500)]
    out = list(datagrams.cycles(payloads, times, 32768))
    assert sum(k for _, k in out) == 500 and all(len(d) <= 32768 for d, _ in out) and len(out) > 1
    got_t, got_p = [], []
    for d, k in out:
        kind, body = datagrams.kind_of(d)
        assert kind == datagrams.CYCLES and len(d) == datagrams.CYCLES_HEADER + k * (8 + 172)
        t, p = datagrams.read_cycles(body)
        got_t += t
        got_p += p
    assert got_t == times and got_p == payloads
    kind, body = datagrams.kind_of(datagrams.fault(-5, b'{"kind":"stale"}'))
    assert kind == datagrams.FAULT and datagrams.read_fault(body) == (-5, b'{"kind":"stale"}')
    kind, body = datagrams.kind_of(datagrams.json_message(datagrams.STATUS, {"x": math.nan, "y": [1.5, math.inf]}))
    assert kind == datagrams.STATUS and datagrams.read_json(body) == {"x": None, "y": [1.5, None]}


def test_a_forward_and_a_bridge_agree_over_a_real_socket(tmp_path):
    path = str(tmp_path / "fwd")
    bridge = Bridge({"control": str(tmp_path / "no-daemon"), "bind": "127.0.0.1", "port": 0,
                     "forward": path, "services": False})
    try:
        assert bridge.sock is not None, "the live view could not serve here"
        fwd = Forward(path)
        payloads, times = [bytes(172)] * 300, [10**6 * i for i in range(300)]
        fwd.json(datagrams.RUN, {"config": {"loop": {"rate_hz": 1000.0}}})
        fwd.messages(datagrams.CYCLES, payloads, times)
        fwd.messages(datagrams.FAULT, [b'{"t":0.1,"kind":"stale","detail":{}}'], [10**8])
        fwd.json(datagrams.STATUS, {"t": 0.3, "cycles": 300})
        fwd.close()
        assert fwd.sent == 301 and fwd.dropped == 0      # messages: 300 cycles and the fault
        bridge.sock.setblocking(False)
        kinds = []
        while True:
            try:
                data = bridge.sock.recv(1 << 20)
            except BlockingIOError:
                break
            kinds.append(data[:1])
            bridge._datagram(data)
        assert kinds[0] == datagrams.RUN and kinds[-1] == datagrams.STATUS
        assert bridge.received == bridge.published == 300
        assert bridge.lv.run_message == {"config": {"loop": {"rate_hz": 1000.0}}}
        assert bridge.exp_status == {"t": 0.3, "cycles": 300}
        last = Forward(path)
        last.json(datagrams.LAST_STATUS, {"t": 0.3})
        last.close()
        bridge._datagram(bridge.sock.recv(1 << 20))
        assert bridge.exp_status is None          # the experiment's writer ended
    finally:
        bridge.close()

"""Recorder / read_cycles: real MCAP files written by the writer process, read back."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk

from epneu_rt.record.fields import (CYCLE_FIELDS, CYCLE_TOPIC, FAULT_TOPIC, FIELD_INDEX, FIELD_NAMES, FLAG_FAULTED,
                                    FLAG_SAFE_STOP)
from epneu_rt.record import Recorder, RecordingError, read_cycles, rotated_name

N = len(FIELD_NAMES)


def make_row(i: int, dt: float = 1e-3) -> tuple:
    vals = [i * dt, i] + [math.sin(0.01 * i + k) * 10.0 ** (k % 7 - 3) for k in range(N - 2)]
    vals[FIELD_INDEX["flags"]] = i % 32
    return tuple(vals)


def significant(x: np.ndarray, bits: int) -> np.ndarray:
    """x rounded to ``bits`` significant bits (to nearest even) as float32, written out here on
    its own: the mantissa from frexp, scaled to an integer of ``bits`` bits, rounded."""
    with np.errstate(invalid="ignore", over="ignore"):
        m, e = np.frexp(x)                  # x = m 2^e, 0.5 <= |m| < 1
        r = np.ldexp(np.rint(m * 2.0 ** bits), e - bits)
        return np.where(np.isfinite(x), r, x).astype(np.float32)


def logged(rows) -> np.ndarray:
    """The rows as the log gives them back (epneu_rt/record/fields.py, written out here on its
    own): the signals rounded to float32 (eleven of them to 16 significant bits), the timing to
    whole microseconds, ``t`` from the
    message's log time (ns), ``u``, ``u_N`` and ``u_d`` rebuilt from u_P, flags and delta_hat."""
    a = np.array(rows, dtype=float)
    out = a.copy()
    col = FIELD_INDEX
    for name in ("y", "y_true", "y_ref", "sigma_star"):
        out[:, col[name]] = a[:, col[name]].astype(np.float32)
    for name in ("sigma", "sigma_dot", "sigma_ddot", "v_hat", "p_P", "p_N", "u_P", "u_n", "delta_hat", "f_ext_ref",
                 "f_ext"):
        out[:, col[name]] = significant(a[:, col[name]], 16)
    for name in ("compute_us", "wakeup_us"):       # uint32: a negative time (never measured) is 0
        out[:, col[name]] = np.clip(np.rint(a[:, col[name]]), 0.0, 2.0 ** 32 - 1)
    out[:, col["t"]] = np.floor(a[:, col["t"]] * 1e9 + 0.5) / 1e9
    safe = (a[:, col["flags"]].astype(np.int64) & (FLAG_FAULTED | FLAG_SAFE_STOP)) != 0
    u_P = out[:, col["u_P"]]
    out[:, col["u"]] = np.where(safe, 0.0, u_P)
    out[:, col["u_N"]] = np.where(safe, u_P, -u_P)
    out[:, col["u_d"]] = -out[:, col["delta_hat"]]
    return out


def write_rows(path, rows, **kw) -> dict:
    kw.setdefault("metadata", {"config": {"loop": {"rate_hz": 1000.0}}, "design": {"tf": 2.0}})
    rec = Recorder(str(path), **kw)
    rec.start()
    for r in rows:
        rec.record(r)
    return rec.close()


def test_round_trip_nan_schema_metadata_faults(tmp_path):
    path = tmp_path / "run.mcap"
    rows = [make_row(i) for i in range(3000)]
    nan_row = list(make_row(3000))
    nan_row[FIELD_INDEX["y_true"]] = float("nan")
    nan_row[FIELD_INDEX["sigma"]] = float("inf")
    rows.append(tuple(nan_row))
    meta = {"config": {"controller": {"tf": 2.0, "tracking_q": None}, "x": [1, 2.5]},
            "design": {"tf": 2.0, "K": [[1.0, 2.0, 3.0]], "bad": float("nan")}}
    rec = Recorder(str(path), metadata=meta)
    rec.start()
    for r in rows[:1500]:
        rec.record(r)
    rec.record_fault(1.2, "stale", {"cycles": 5, "value": float("nan")})
    for r in rows[1500:]:
        rec.record(r)
    st = rec.close()
    assert st == rec.close()          # idempotent
    assert st["messages"] == len(rows) and st["dropped"] == 0 and st["fault_messages"] == 1
    assert st["files"] == [str(path)] and st["path"] == str(path) and st["error"] is None
    assert 0 < st["peak_queue"] <= 8192

    log = read_cycles(str(path))
    assert not log.truncated
    assert log.names == FIELD_NAMES
    assert log.data.shape == (len(rows), N)
    # as the message stores them (float32 signals, whole-us timing; t, u, u_N, u_d derived),
    # inf and NaN included; flags (i % 32) put every other row group in the safe state
    assert np.array_equal(log.data, logged(rows), equal_nan=True)
    # ... i.e. each within its rounding of the loop's value
    expected = np.array(rows, dtype=float)
    signals = [FIELD_INDEX[n] for n in FIELD_NAMES if n not in ("t", "seq", "u", "u_N", "u_d", "flags",
                                                                 "compute_us", "wakeup_us")]
    bits = {n: 24 for n in FIELD_NAMES} | {n: 16 for n in ("sigma", "sigma_dot", "sigma_ddot", "v_hat", "p_P", "p_N",
                                                            "u_P", "u_n", "delta_hat", "f_ext_ref", "f_ext")}
    for j in signals:
        b = bits[FIELD_NAMES[j]]
        assert np.allclose(log.data[:, j], expected[:, j], rtol=2.0 ** -b, atol=0.0, equal_nan=True), FIELD_NAMES[j]
    # the 16-bit fields really are rounded (their low 8 float32 mantissa bits zero), the others not
    low = lambda name: log.column(name).astype(np.float32).view(np.uint32) & np.uint32(0xFF)
    assert not low("p_P").any() and not low("u_P").any() and low("y").any() and low("y_ref").any()
    for name in ("seq", "flags"):
        assert np.array_equal(log.column(name), expected[:, FIELD_INDEX[name]])
    for name in ("compute_us", "wakeup_us"):
        assert np.max(np.abs(log.column(name) - np.maximum(expected[:, FIELD_INDEX[name]], 0.0))) <= 0.5
    assert np.max(np.abs(log.column("t") - expected[:, 0])) < 1e-12
    assert np.array_equal(log.column("seq"), np.arange(len(rows)))
    assert math.isnan(log.column("y_true")[-1]) and log.column("sigma")[-1] == math.inf
    assert log.metadata["config"] == {"controller": {"tf": 2.0, "tracking_q": None}, "x": [1, 2.5]}
    assert log.metadata["design"] == {"tf": 2.0, "K": [[1.0, 2.0, 3.0]], "bad": None}
    assert log.metadata["recording"]["start_unix_ns"] > 1.6e18
    assert log.metadata["recording"]["encoding"] == "ros2msg/cdr"
    t0 = log.metadata["clock"]["t0_unix_ns"]
    assert abs(t0 / 1e9 - time.time()) < 120
    assert log.faults == [{"t": 1.2, "kind": "stale", "detail": {"cycles": 5, "value": None}}]

    # the official readers: seeking reader with summary, ROS 2 decoding of the messages by
    # mcap's own ros2msg/CDR decoder (not ours), CRC-validating stream reader
    from mcap_ros2.decoder import DecoderFactory

    from epneu_rt.record.fields import CYCLE_MSG_NAMES
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(rows) + 1
        schemas = {s.name: s for s in summary.schemas.values()}
        chans = {c.topic: c for c in summary.channels.values()}
        assert chans[CYCLE_TOPIC].message_encoding == "cdr"
        assert chans[FAULT_TOPIC].message_encoding == "json"
        cyc = summary.schemas[chans[CYCLE_TOPIC].schema_id]
        assert cyc.encoding == "ros2msg" and cyc.name == "epneu_rt/msg/Cycle"
        text = cyc.data.decode()
        from epneu_rt.record.fields import CYCLE_DERIVED, CYCLE_TYPES
        for name, _typ, desc in CYCLE_FIELDS:
            if name in CYCLE_DERIVED:       # not stored: named with its rule
                assert f"# @derived {name} {CYCLE_DERIVED[name]}: " in text
                assert f" {CYCLE_MSG_NAMES.get(name, name)}  #" not in text
            else:
                assert f"{CYCLE_TYPES[name]} {CYCLE_MSG_NAMES.get(name, name)}  # {desc}" in text
        assert "float64" not in text and text.count("float32 ") == 15
        assert text.count("# @significant_bits ") == 11 and "# @significant_bits p_p 16: " in text
        assert schemas["epneu_rt.Fault"].encoding == "jsonschema"
        decoded = [(m, d) for _s, ch, m, d in reader.iter_decoded_messages(topics=[CYCLE_TOPIC])]
        assert len(decoded) == len(rows)
        m, _ = decoded[10]
        assert m.log_time == m.publish_time == 10_000_000
        stored = [n for n in FIELD_NAMES if n not in CYCLE_DERIVED]
        got = np.array([[getattr(d, CYCLE_MSG_NAMES.get(n, n)) for n in stored] for _m, d in decoded])
        assert np.array_equal(got, log.data[:, [FIELD_INDEX[n] for n in stored]], equal_nan=True)
        assert isinstance(decoded[5][1].seq, int) and decoded[5][1].flags == 5
        names = {m.name for m in reader.iter_metadata()}
        assert {"config", "design", "recording", "clock"} <= names
    with open(path, "rb") as fh:
        assert sum(1 for _ in StreamReader(fh, validate_crcs=True).records) > len(rows)


def test_drops_counted_when_ring_full(tmp_path):
    path = tmp_path / "burst.mcap"
    rows = [make_row(i) for i in range(20000)]
    st = write_rows(path, rows, queue_size=16)
    assert st["dropped"] > 0
    assert st["messages"] + st["dropped"] == len(rows)
    assert st["peak_queue"] == 16
    log = read_cycles(path)
    assert len(log) == st["messages"]
    assert np.all(np.diff(log.column("seq")) >= 1)       # in order, gaps where dropped


def test_record_before_start_and_bad_args(tmp_path):
    rec = Recorder(str(tmp_path / "x.mcap"), metadata={})
    with pytest.raises(RecordingError):
        rec.record(make_row(0))
    assert rec.close()["messages"] == 0
    with pytest.raises(TypeError):
        Recorder(str(tmp_path / "y.mcap"), metadata={"config": [1, 2]})
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises((RecordingError, OSError)):
        Recorder(str(blocker / "sub" / "z.mcap"), metadata={}).start()


def test_rotation_by_time_and_size_stitched(tmp_path):
    path = tmp_path / "rot.mcap"
    rows = [make_row(i) for i in range(3500)]           # 3.5 s of log time at 1 kHz
    st = write_rows(path, rows, rotate_s=1.0)
    assert st["files"] == [rotated_name(str(path), i) for i in range(4)]
    assert st["files"][1].endswith("rot.001.mcap")
    counts = []
    for f in st["files"]:
        one = read_cycles([f])
        assert not one.truncated and one.metadata["design"] == {"tf": 2.0}
        counts.append(len(one))
    assert counts == [1000, 1000, 1000, 500]
    assert read_cycles(st["files"][2]).column("t")[0] == pytest.approx(2.0)
    log = read_cycles(path)
    assert len(log) == 3500 and log.files == st["files"]
    assert np.array_equal(log.column("seq"), np.arange(3500))
    assert len(read_cycles(st["files"])) == 3500

    # size rotation
    path2 = tmp_path / "size.mcap"
    st2 = write_rows(path2, [make_row(i) for i in range(6000)], rotate_mb=0.02, chunk_size=4096)
    assert len(st2["files"]) >= 3
    assert all(os.path.getsize(f) < 60_000 for f in st2["files"])
    assert np.array_equal(read_cycles(path2).column("seq"), np.arange(6000))

    # a stale sibling of an earlier, longer run is not stitched onto a new run
    st3 = write_rows(path, [make_row(i) for i in range(500)], rotate_s=1.0)
    assert st3["files"] == [str(path)] and os.path.exists(rotated_name(str(path), 1))
    assert len(read_cycles(path)) == 500


CHILD = textwrap.dedent("""
    import math, sys, time
    from epneu_rt.record import Recorder
    from epneu_rt.record.fields import FIELD_NAMES
    rec = Recorder(sys.argv[1], metadata={"design": {"tf": 1.0}}, queue_size=8192)
    rec.start()
    n = len(FIELD_NAMES)
    t0 = time.monotonic()
    print("START", time.time(), rec.writer_pid, flush=True)
    i = 0
    while True:
        t = time.monotonic() - t0
        rec.record((t, i) + tuple(math.sin(t + k) for k in range(n - 2)))
        i += 1
        if i % int(sys.argv[2]) == 0:
            time.sleep(0.001)
""")


def _start_child(tmp_path, path, rows_per_ms=2):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(rows_per_ms)], stdout=subprocess.PIPE,
                            start_new_session=True, text=True)
    line = proc.stdout.readline().split()
    assert line and line[0] == "START", line
    return proc, float(line[1]), int(line[2])


@pytest.mark.parametrize("rows_per_ms", [1, 20])
def test_sigkill_whole_group_loses_at_most_a_chunk_or_second(tmp_path, capsys, rows_per_ms):
    """kill -9 the loop's whole process group (writer included) while recording."""
    path = tmp_path / "killed.mcap"
    proc, start_wall, _writer = _start_child(tmp_path, path, rows_per_ms)
    time.sleep(2.0)
    killed_at = time.time()
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(0.05)
    log = read_cycles(path)
    assert log.truncated
    t = log.column("t")
    expected_last = killed_at - start_wall
    loss_s = expected_last - t[-1]
    rate = (len(t) - 1) / (t[-1] - t[0])
    with capsys.disabled():
        print(f"\n[recording] SIGKILL loss: {loss_s:.3f} s (~{loss_s * rate:.0f} rows at {rate:.0f} rows/s),"
              f" {len(t)} rows kept")
    assert len(t) > 1000
    assert loss_s < 1.0
    assert np.array_equal(log.column("seq"), np.arange(len(t)))
    assert log.metadata["design"] == {"tf": 1.0}


def test_parent_sigkill_writer_finishes_file(tmp_path):
    path = tmp_path / "orphan.mcap"
    proc, start_wall, writer_pid = _start_child(tmp_path, path)
    time.sleep(1.0)
    killed_at = time.time()
    proc.kill()                                  # only the loop process
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline:
        try:
            os.kill(writer_pid, 0)
        except ProcessLookupError:
            break
        try:                                     # reap if it became our child (it does not)
            os.waitpid(writer_pid, os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.05)
    log = read_cycles(path)
    assert not log.truncated                     # footer written: the writer finished the file
    assert killed_at - start_wall - log.column("t")[-1] < 0.1
    with open(path, "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count == len(log)


def test_not_mcap_and_missing(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_cycles(tmp_path / "nope.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(ValueError):
        read_cycles(bad)


@pytest.mark.slow
def test_measure_figures(tmp_path, capsys):
    """Hot-path cost and writer throughput: printed, not asserted (a default-run test must not
    depend on the machine's speed or load; scripts/bench-loop measures the loop)."""
    n_rows = 60000
    rows = [make_row(i) for i in range(n_rows)]
    rec = Recorder(str(tmp_path / "perf.mcap"), metadata={}, queue_size=n_rows)
    rec.start()
    pc = time.perf_counter_ns
    lat = np.empty(n_rows)
    record = rec.record
    t0 = time.perf_counter()
    for i, r in enumerate(rows):
        a = pc()
        record(r)
        lat[i] = pc() - a
    while rec.stats()["messages"] < n_rows and time.perf_counter() - t0 < 30:
        time.sleep(0.002)
    elapsed = time.perf_counter() - t0
    st = rec.close()
    assert st["messages"] == n_rows and st["dropped"] == 0
    p50, p99 = np.percentile(lat, [50, 99]) / 1000
    with capsys.disabled():
        print(f"\n[recording] record() p50 {p50:.2f} us, p99 {p99:.2f} us; "
              f"writer {n_rows / elapsed:.0f} rows/s (producer flat out on the other core)")


def test_public_names_and_jsonable():
    import epneu_rt.record as record
    for name in ("Recorder", "RecordingError", "read_cycles", "open_cycles", "CycleStream", "CycleLog",
                 "rotated_name", "cycle_schema", "jsonable"):
        assert name in record.__all__ and hasattr(record, name)
    nan, inf = float("nan"), float("inf")
    assert record.jsonable({"a": nan, "b": [1.5, -inf, (2, nan)], 3: {"c": (inf,)}, "d": None, "e": True}) == \
        {"a": None, "b": [1.5, None, [2, None]], "3": {"c": [None]}, "d": None, "e": True}
    assert record.jsonable(np.array([1.0, np.nan])) == [1.0, None]
    assert json.loads(json.dumps(record.jsonable({"x": np.float64("nan")}), allow_nan=False)) == {"x": None}


def test_file_layout_chunked_zstd_indexed(tmp_path):
    """zstd chunks no larger than chunk_size (plus one message) with their CRCs, a message index
    per chunk that points at every message, schemas and channels in the data section and in the
    summary, a data-section CRC: what mcap's readers and Foxglove rely on."""
    path = tmp_path / "w.mcap"
    st = write_rows(path, [make_row(i) for i in range(2000)], chunk_size=8192)
    assert st["messages"] == 2000
    with open(path, "rb") as fh:
        records = list(StreamReader(fh, validate_crcs=True).records)
    header = records[0]
    assert type(header).__name__ == "Header" and header.library == "epneu-rt"
    kinds = [type(r).__name__ for r in records]
    assert kinds.index("Schema") < kinds.index("Message") and kinds.index("Channel") < kinds.index("Message")
    data_end = next(r for r in records if type(r).__name__ == "DataEnd")
    assert data_end.data_section_crc != 0          # checked by StreamReader above
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 10
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert max(ci.uncompressed_size for ci in summary.chunk_indexes) < 8192 + 1000
        # the message indexes: every message found through them, at its log time
        n = 0
        for ci in summary.chunk_indexes:
            assert ci.message_index_offsets and ci.message_index_length > 0
            fh.seek(ci.message_index_offsets[1])
            rs = ReadDataStream(fh)
            assert rs.read1() == 0x07
            rs.read8()
            mi = MessageIndex.read(rs)
            fh.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(fh))
            msgs = [r for r in breakup_chunk(chunk, validate_crc=True) if type(r).__name__ == "Message"]
            assert [ts for ts, _off in mi.records] == [m.log_time for m in msgs]
            assert ci.message_start_time == msgs[0].log_time and ci.message_end_time == msgs[-1].log_time
            n += len(msgs)
        assert n == 2000
        assert len(list(reader.iter_messages(log_time_order=False))) == 2000
    meta = read_cycles(path).metadata["recording"]
    assert meta["writer"] == "epneu_rt.record.writer" and meta["segment"] == 0


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_writer_scheduling_through_realtime_setup(tmp_path):
    """writer_priority > 0: SCHED_FIFO at it; a loop pinned to a CPU: the writer on the others."""
    cpus = sorted(os.sched_getaffinity(0))
    script = textwrap.dedent("""
        import os, sys, json
        from epneu_rt.record import Recorder
        os.sched_setaffinity(0, {int(sys.argv[2])})
        rec = Recorder(sys.argv[1], metadata={}, writer_priority=int(sys.argv[3]))
        rec.start()
        pid = rec.writer_pid
        print(json.dumps({"policy": os.sched_getscheduler(pid), "prio": os.sched_getparam(pid).sched_priority,
                          "cpus": sorted(os.sched_getaffinity(pid))}))
        rec.close()
    """)
    prio = 5
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        prio = 0                    # no CAP_SYS_NICE here: only the affinity is checked
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "s.mcap"), str(cpus[0]), str(prio)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    got = json.loads(out.strip().splitlines()[-1])
    assert got["cpus"] == cpus[1:]
    if prio:
        assert got["policy"] == os.SCHED_FIFO and got["prio"] == prio
    else:
        assert got["policy"] == os.SCHED_OTHER


# --- the former JSON log, damage, bounded memory ---------------------------------------------
JSON_LOG = os.path.join(os.path.dirname(__file__), "data", "json-log-v1.mcap")
#: the fields of the logs written before the load's two (issue 27: f_ext_ref, f_ext)
OLD_FIELD_NAMES = FIELD_NAMES[:FIELD_NAMES.index("wakeup_us") + 1]


def test_a_json_log_written_by_the_previous_code_is_read():
    """tests/data/json-log-v1.mcap: a real 0.6 s `epneu-run --fast` log with a fault, written by
    the code before the binary encoding (one JSON message per cycle, schemas inside chunks).
    Read back equal to an independent decoding of its JSON messages by mcap's own reader."""
    log = read_cycles(JSON_LOG)
    assert not log.truncated and log.names == OLD_FIELD_NAMES and len(log) == 600
    with open(JSON_LOG, "rb") as fh:
        reader = make_reader(fh)
        chans = {c.topic: c for c in reader.get_summary().channels.values()}
        assert chans[CYCLE_TOPIC].message_encoding == "json"
        msgs = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=[CYCLE_TOPIC], log_time_order=False)]
    expected = np.array([[np.nan if d[n] is None else d[n] for n in OLD_FIELD_NAMES] for d in msgs])
    assert np.array_equal(log.data, expected, equal_nan=True)
    assert [f["kind"] for f in log.faults] == ["position_jump"] and log.faults[0]["t"] == pytest.approx(0.4)
    assert log.metadata["design"]["tf"] == 2.0 and "clock" in log.metadata
    # streamed in batches of any size: the same rows
    from epneu_rt.record import open_cycles
    s = open_cycles(JSON_LOG)
    parts = list(s.batches(("t", "u_P"), rows=50))
    assert len(parts) > 1 and s.cycles == 600
    assert np.array_equal(np.concatenate(parts), log.data[:, [FIELD_INDEX["t"], FIELD_INDEX["u_P"]]])


F64_LOG = os.path.join(os.path.dirname(__file__), "data", "cdr-f64-log-v2.mcap")


def test_a_float64_binary_log_written_by_the_previous_code_is_read_exactly():
    """tests/data/cdr-f64-log-v2.mcap: a real 0.6 s `epneu-run --fast` log with a fault, written
    by the code before the float32 layout (every field stored, float64). Read back equal, bit
    for bit, to mcap's own ROS 2 decoding of its messages: nothing derived, nothing rounded."""
    from mcap_ros2.decoder import DecoderFactory

    from epneu_rt.record.fields import CYCLE_MSG_NAMES
    log = read_cycles(F64_LOG)
    assert not log.truncated and log.names == OLD_FIELD_NAMES and len(log) == 601
    with open(F64_LOG, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        text = next(s for s in reader.get_summary().schemas.values() if s.name == "epneu_rt/msg/Cycle").data.decode()
        msgs = [d for _s, _c, _m, d in reader.iter_decoded_messages(topics=[CYCLE_TOPIC])]
    assert "float64 t " in text and "@derived" not in text
    expected = np.array([[getattr(d, CYCLE_MSG_NAMES.get(n, n)) for n in OLD_FIELD_NAMES] for d in msgs], dtype=float)
    assert np.array_equal(log.data, expected, equal_nan=True)
    assert [f["kind"] for f in log.faults] == ["position_jump"]


def _chunk_offsets(path):
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary().chunk_indexes


@pytest.mark.parametrize("where", ["chunk", "message_index"])
def test_a_flipped_bit_anywhere_is_damage_not_data(tmp_path, where):
    path = tmp_path / "run.mcap"
    write_rows(path, [make_row(i) for i in range(3000)], chunk_size=8192)
    ci = _chunk_offsets(path)[3]
    data = bytearray(path.read_bytes())
    if where == "chunk":          # inside the compressed records: the chunk CRC
        pos = ci.chunk_start_offset + ci.chunk_length - 100
    else:                         # a message index entry (read past unparsed): the data section CRC
        pos = ci.message_index_offsets[1] + 20
    data[pos] ^= 0x04
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt"):
        read_cycles(bad)
    # the same damage in a file cut short (no data section CRC left): a chunk is still caught
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data[:ci.chunk_start_offset + ci.chunk_length + 4000]))
    if where == "chunk":
        with pytest.raises(ValueError, match="corrupt"):
            read_cycles(cut)
    else:
        assert read_cycles(cut).truncated


BOUNDED = textwrap.dedent("""
    import json, resource, sys
    import numpy as np
    from epneu_rt.record import open_cycles
    from epneu_rt.record.cdr import CycleEncoding
    from epneu_rt.record.mcapfile import McapFile
    path, n = sys.argv[1], int(sys.argv[2])
    enc = CycleEncoding()
    if sys.argv[3] == "write":
        with open(path, "wb") as fh:                       # a long log, written block by block
            f = McapFile(fh, chunk_size=65536)
            f.register_schema(enc.schema_name, enc.schema_encoding, enc.schema_data)
            f.register_channel("/epneu/cycle", "cdr", 1)
            f.add_metadata("recording", {"run_id": '"r"'})
            for i0 in range(0, n, 100000):
                i = np.arange(i0, min(n, i0 + 100000))
                rows = np.zeros((len(i), len(enc.names)))
                rows[:, 0] = i * 1e-3
                rows[:, 1] = i
                rows[:, 2] = (i % 1000) * 1e-6
                f.add_batch(1, (i * 1_000_000).astype(np.uint64), enc.encode(rows), i.astype(np.uint32))
            f.finish()
        sys.exit(0)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss    # a fresh process: imports only
    s = open_cycles(path)
    count, total = 0, 0.0
    for b in s.batches():
        count += len(b)
        total += float(b[:, 1].sum())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"count": count, "total": total, "base_kb": base, "peak_kb": peak, "truncated": s.truncated}))
""")


@pytest.mark.slow
def test_the_reader_streams_a_long_log_in_bounded_memory(tmp_path):
    """A 1.2 M-cycle log (20 min at 1 kHz: 200 MB as a float array) read in one pass: the reading
    process grows by far less than the data (its peak RSS is checked, not any time)."""
    n = 1_200_000
    script = tmp_path / "bounded.py"
    script.write_text(BOUNDED)
    for mode in ("write", "read"):
        out = subprocess.run([sys.executable, str(script), str(tmp_path / "long.mcap"), str(n), mode],
                             capture_output=True, text=True, timeout=600, check=True).stdout
    got = json.loads(out.strip().splitlines()[-1])
    assert got["count"] == n and got["total"] == float(n * (n - 1) // 2) and not got["truncated"]
    growth_mb = (got["peak_kb"] - got["base_kb"]) / 1024
    assert growth_mb < 60, f"reading grew the process by {growth_mb:.0f} MB"


def test_the_writer_imports_this_package_not_one_in_the_working_directory(tmp_path):
    """`python -c` puts the working directory first on sys.path: a writer started from another
    checkout's folder imported that checkout's writer (a before/after benchmark run from one
    tree measured the other's writer). The writer now starts in this package's own root."""
    fake = tmp_path / "epneu_rt"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise SystemExit('the epneu_rt of the working directory was imported')\n")
    out = tmp_path / "x.mcap"
    code = ("import sys; sys.path.remove('') if '' in sys.path else None\n"
            "from epneu_rt.record import Recorder\n"
            f"r = Recorder({str(out)!r}, metadata={{}}); r.start(); r.record((0.0,) * {N}); print(r.close()['messages'])")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == "1", p.stderr
    assert read_cycles(out).metadata["recording"]["encoding"] == "ros2msg/cdr"


@pytest.mark.parametrize("chunk_size", [1, 172, 1000, 65536])
def test_a_batch_of_room_messages_ends_its_chunk_exactly(tmp_path, chunk_size):
    """The writer adds at most ``McapFile.room(size)`` messages at a time, so when a chunk ends
    no message of the batch is left in the next chunk: the file then holds every message
    counted (the ``durable`` accounting of a failed recording relies on it)."""
    import io

    from epneu_rt.record.cdr import CycleEncoding
    from epneu_rt.record.mcapfile import McapFile

    enc = CycleEncoding()
    f = McapFile(io.BytesIO(), chunk_size=chunk_size, compression="")
    f.register_schema(enc.schema_name, enc.schema_encoding, enc.schema_data)
    f.register_channel(CYCLE_TOPIC, enc.message_encoding, 1)
    rows = np.zeros((5000, len(enc.names)))
    msgs = enc.encode(rows)
    ns = np.arange(len(rows), dtype=np.uint64)
    seq = np.arange(len(rows), dtype=np.uint32)
    i = 0
    for k in range(3):
        room = f.room(enc.size)
        assert room >= 1
        if room > 1:                 # one short: the chunk stays open
            f.add_batch(1, ns[i:i + room - 1], msgs[i:i + room - 1], seq[i:i + room - 1])
            assert f.chunks_ended == k and f.pending_bytes > 0
            i += room - 1
            assert f.room(enc.size) == 1
        f.add_batch(1, ns[i:i + 1], msgs[i:i + 1], seq[i:i + 1])
        i += 1
        assert f.chunks_ended == k + 1 and f.pending_bytes == 0
    assert f.stats.message_count == i


@pytest.mark.parametrize("kind", ["ismc", "ism_sign"])
def test_the_fields_the_message_derives_follow_from_the_loops_rows(kind):
    """The log does not store t, u, u_N, u_d (epneu_rt/record/fields.py): the loop's own float64
    rows must satisfy the rules the reader rebuilds them by, exactly, through a fault (safe
    state) and the final safe write."""
    from epneu_rt import config
    from epneu_rt.assemble import build_backend, build_controller
    from epneu_rt.runtime.loop import Runtime
    from epneu_rt.simulate import MemoryRecorder

    cfg = config.load("configs/ideal.yaml", [f"controller.kind={kind}", "loop.mode=fast", "loop.duration=3.0",
                                             "sim.faults=[{kind: spike, start: 2.5, duration: 0.01, value: 0.01}]"])
    backend = build_backend(cfg)
    rec = MemoryRecorder(backend.world.plant)
    rt = Runtime(cfg, backend, build_controller(cfg), recorder=rec)
    rt.arm()
    try:
        rt.run()
    finally:
        backend.close()
    a = np.array([r for r, *_ in rec.rows], dtype=float)
    col = FIELD_INDEX
    safe = (a[:, col["flags"]].astype(np.int64) & (FLAG_FAULTED | FLAG_SAFE_STOP)) != 0
    assert safe.sum() > 100 and not safe[:2000].any()       # the fault latched, the run went on safe
    u_P = a[:, col["u_P"]]
    assert np.array_equal(a[:, col["u"]], np.where(safe, 0.0, u_P))
    assert np.array_equal(a[:, col["u_N"]], np.where(safe, u_P, -u_P))
    assert np.all(a[:, col["u_d"]] == -a[:, col["delta_hat"]])
    k = np.arange(len(a))
    assert np.array_equal(np.floor(a[:-1, col["t"]] * 1e9 + 0.5), k[:-1] * 1_000_000)    # t = k T, in ns
    if kind == "ism_sign":
        assert set(np.unique(np.abs(a[~safe, col["u_d"]]))) <= {0.0, 150.0}


def test_a_cycle_schema_with_a_bad_derivation_is_refused_naming_it():
    """A schema read from a file: an unknown rule, or a rule whose inputs the message does not
    store, is a clear error (the reader adds the file and schema names), never a wrong column."""
    from epneu_rt.record.cdr import CycleEncoding

    base = CycleEncoding().text
    with pytest.raises(ValueError, match="derived field 'u': unknown rule 'guess'"):
        CycleEncoding(text=base.replace("# @derived u applied_u_P", "# @derived u guess"))
    no_flags = "\n".join(line for line in base.splitlines() if not line.startswith("uint32 flags"))
    with pytest.raises(ValueError, match=r"derived field 'u' \(applied_u_P\) needs flags, not stored"):
        CycleEncoding(text=no_flags)


def test_integer_fields_are_rounded_and_clamped_never_wrapped():
    from epneu_rt.record.cdr import CycleEncoding

    enc = CycleEncoding()
    rows = np.zeros((4, N))
    rows[:, FIELD_INDEX["compute_us"]] = [3.4, 3.6, -2.0, 1e12]
    rows[:, FIELD_INDEX["seq"]] = [float("nan"), 1e30, -1.0, 7.0]
    got = enc.decode(enc.encode(rows), ("compute_us", "seq"), np.arange(4, dtype=np.uint64))
    assert got[:, 0].tolist() == [3.0, 4.0, 0.0, 2.0 ** 32 - 1]
    assert got[0, 1] == -1.0 and 9.2e18 < got[1, 1] < 2.0 ** 63 and got[2:, 1].tolist() == [-1.0, 7.0]


def test_significant_bits_round_once_to_nearest_even_and_keep_nan_and_inf():
    from epneu_rt.record.cdr import round_significant_bits

    x = np.array([1.0, 1 + 2.0 ** -16, 1 + 3 * 2.0 ** -16, 1 + 2.0 ** -17 + 2.0 ** -40, 500003.3, -2.5e-3, 0.0,
                  -0.0, math.nan, math.inf, -math.inf, 1e39])
    got = round_significant_bits(x, 16)
    assert got.dtype == np.float32
    # 1 + 2^-16 is half way between two 16-bit values: to the even one; 1 + 3 2^-16 up; a value
    # rounded from float64 in one step (a float32 cast first would have lost the 2^-40)
    assert got[:4].tolist() == [1.0, 1.0, 1 + 2.0 ** -14, 1.0]
    assert got[4] == 500000.0 and got[5] == np.float32(significant(np.array([-2.5e-3]), 16)[0])
    assert got[6] == 0.0 and math.copysign(1.0, got[7]) == -1.0
    assert math.isnan(got[8]) and got[9] == math.inf and got[10] == -math.inf and got[11] == math.inf
    rng = np.random.default_rng(5)
    y = rng.normal(size=20000) * 10.0 ** rng.integers(-9, 9, 20000)
    r = round_significant_bits(y, 16)
    assert np.array_equal(r, significant(y, 16))                   # the independent model
    assert np.max(np.abs(r.astype(float) - y) / np.abs(y)) <= 2.0 ** -16
    assert not (r.view(np.uint32) & np.uint32(0xFF)).any()
    assert np.array_equal(round_significant_bits(y, 24), y.astype(np.float32))


def test_a_cycle_schema_with_bad_significant_bits_is_refused_naming_it():
    from epneu_rt.record.cdr import CycleEncoding, definition, parse_significant_bits

    base = CycleEncoding().text
    assert parse_significant_bits(base)["u_cmd_p"] == 16 and "y" not in parse_significant_bits(base)
    with pytest.raises(ValueError, match="'flags': only a stored float32 field"):
        CycleEncoding(text=base + "# @significant_bits flags 8: no\n")
    with pytest.raises(ValueError, match="significant bits of 'y' must be 1..24, got 30"):
        CycleEncoding(text=base + "# @significant_bits y 30: no\n")
    # a schema without the lines (every log before them) keeps every float32 bit
    plain = CycleEncoding(text=definition(significant_bits={}))
    assert plain.significant_bits == {} and "@significant_bits" not in plain.text
    rows = np.zeros((1, N))
    rows[0, FIELD_INDEX["p_P"]] = 500003.3
    assert plain.decode(plain.encode(rows), ("p_P",))[0, 0] == np.float32(500003.3)
    assert CycleEncoding().decode(CycleEncoding().encode(rows), ("p_P",))[0, 0] == 500000.0

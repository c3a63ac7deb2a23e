#!/usr/bin/env python3
"""Check a HIL run's results (the folder scripts/hil/inner filled) and print its figures.

Checks the daemon's summary (cycles, no faults, tracking within bounds, backend counters
for the injected frames), the MCAP file (readable, one message per cycle and the final safe
write), and the wire: every frame candump saw is decoded with cantools against the DBC,
independently of the daemon's own codec -- command pairs consistent (u_N = -u_P, |u| <= 10 V),
status frames valid, and the command voltages on the wire equal the u_P the daemon recorded.
With the load commanded: the load's frames both ways, 0 N in the safe state, the recorded
reference on the wire, and each cycle's logged force the load frame of the very sample it
answers (on the wire before the answer: a load frame that trails the sensor frame, the
trigger, is read a cycle late), Fig. 2 from the log.

Capture loss is not the daemon's loss: candump runs with a large receive buffer (``-r``) and
its drop counter (``-d``: ``DROPCOUNT`` lines, the kernel's SO_RXQ_OVFL count of frames its
socket had no room for). The daemon's frames count as missing only beyond what candump says
it dropped: the daemon's own transmit counter (``tx_frames``) against the frames captured,
and the emulator (a second, independent receiver on the bus) must have received every
command the daemon sent. The checks on the capture's contents (pairs, counters, voltages in
order) allow exactly as many gaps as candump reported dropping.

    scripts/hil/check.py OUT [--duration S] [--max-sigma-after-tf M] [--json]
Exit 0 if every check passed; writes OUT/hil-result.json.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)


def parse_candump(path, drops=None):
    """``(ts) iface ID#DATA`` lines -> list of (ts, id, extended, remote, data bytes).
    ``drops``: a list that receives candump's ``DROPCOUNT`` totals (``-d``)."""
    frames = []
    with open(path, encoding="ascii", errors="replace") as fh:
        for line in fh:
            if line.startswith("DROPCOUNT:"):
                # DROPCOUNT: dropped N CAN frame(s) on 'vcan0' socket (total drops M)
                tail = line.rsplit("total drops", 1)[-1].strip(" )\n")
                if drops is not None and tail.isdigit():
                    drops.append(int(tail))
                continue
            parts = line.split()
            if len(parts) != 3 or "#" not in parts[2]:
                continue
            ident, _, data = parts[2].partition("#")
            ts = float(parts[0].strip("()"))
            remote = data.startswith("R")
            frames.append((ts, int(ident, 16), len(ident) == 8, remote,
                           b"" if remote else bytes.fromhex(data)))
    return frames


def _in_wire_order(frames, decoded, fids):
    """The decoded frames of ``fids`` in wire order (``decoded`` holds each ID's in order)."""
    its = {fid: iter(decoded[fid]) for fid in fids}
    for _ts, fid, ext, rtr, _data in frames:
        if not ext and not rtr and fid in its:
            yield next(its[fid])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--duration", type=float, default=float(os.environ.get("HIL_DURATION", 4)))
    ap.add_argument("--max-sigma-at-tf", type=float, default=1.0e-3, help="m")
    ap.add_argument("--max-sigma-after-tf", type=float, default=2.0e-3, help="m")
    ap.add_argument("--dbc", default=os.path.join(ROOT, "hal", "epneu.dbc"))
    args = ap.parse_args(argv)
    out = args.out

    import cantools
    import yaml

    checks: list[tuple[str, bool, str]] = []

    def check(name, ok, detail=""):
        checks.append((name, bool(ok), str(detail)))

    result: dict = {"out": out}
    bench = yaml.safe_load(open(os.path.join(ROOT, "configs", "bench.yaml"), encoding="utf-8"))
    ids = bench["can"]["ids"]
    rate = float(bench["loop"]["rate_hz"])
    expected_cycles = int(round(args.duration * rate))

    # --- the daemon's summary ------------------------------------------------------
    try:
        summary = json.load(open(os.path.join(out, "summary.json"), encoding="utf-8"))
    except (OSError, ValueError) as exc:
        check("summary.json readable", False, exc)
        summary = None
    rc = open(os.path.join(out, "inner.rc")).read().strip() if os.path.exists(os.path.join(out, "inner.rc")) else "?"
    check("epneu-run exit code 0", rc == "0", f"exit {rc}")
    cycles = None
    if summary is not None:
        t, tr, be = summary["timing"], summary["tracking"], summary.get("backend", {})
        cycles = t["cycles"]
        result["daemon"] = {"cycles": cycles, "trigger": t.get("trigger"), "wall_s": t.get("wall_s"),
                            "realtime_factor": t.get("realtime_factor"), "faults": summary["faults"],
                            "sigma_at_tf_mm": None if tr["sigma_at_tf"] is None else tr["sigma_at_tf"] * 1e3,
                            "max_abs_sigma_after_tf_mm": None if tr["max_abs_sigma_after_tf"] is None
                            else tr["max_abs_sigma_after_tf"] * 1e3,
                            "compute_us": t.get("compute_us"), "record_messages": summary["record"].get("messages"),
                            "backend": be}
        check("cycles", cycles == expected_cycles, f"{cycles} of {expected_cycles}")
        check("no faults", not summary["faults"], summary["faults"])
        s_tf = tr["sigma_at_tf"]
        check("tracking |sigma(tF)|", s_tf is not None and abs(s_tf) <= args.max_sigma_at_tf,
              f"{s_tf!r} m (bound {args.max_sigma_at_tf} m)")
        s_after = tr["max_abs_sigma_after_tf"]
        check("tracking sup |sigma| after tF", s_after is not None and s_after <= args.max_sigma_after_tf,
              f"{s_after!r} m (bound {args.max_sigma_after_tf} m)")
        rec = summary["record"]
        check("record messages = cycles + the final safe write, nothing lost",
              rec.get("messages") == cycles + rec.get("stop_rows", 0) and not rec.get("lost") and not rec.get("dropped"),
              f"{rec.get('messages')} messages, {rec.get('stop_rows')} stop row, "
              f"{rec.get('dropped')} dropped, {rec.get('lost')} lost")
        check("malformed frame counted (bad_length 1)", be.get("bad_length") == 1, be.get("bad_length"))
        # The kernel filter (can.kernel_filters, default on with socketcan) passes the sensor ID in
        # standard format only; of the injected frames only the remote frame on 0x201 reaches the
        # daemon, where it is ignored and counted. Without the filter all three would be counted.
        filtered = bench["can"].get("kernel_filters", True)
        want = 1 if filtered else 3
        check(f"foreign frames ignored and counted (foreign_ids = {want})", be.get("foreign_ids") == want,
              be.get("foreign_ids"))
        for k in ("error_frames", "tx_failures", "counter_jumps", "rx_errors"):
            check(f"backend {k} = 0", be.get(k) == 0, be.get(k))

    # --- the MCAP file ------------------------------------------------------------------
    mcap_path = os.path.join(out, "hil.mcap")
    try:
        from mcap.reader import make_reader

        from epneu_rt.record import open_cycles
        from epneu_rt.record.fields import CYCLE_TOPIC

        # mcap's own reader counts the cycle messages from the summary (its statistics and the
        # channels); ours streams u_P out of the chunks in bounded memory, CRCs checked
        with open(mcap_path, "rb") as fh:
            summ = make_reader(fh).get_summary()
        cyc = [cid for cid, ch in summ.channels.items() if ch.topic == CYCLE_TOPIC]
        n = sum(summ.statistics.channel_message_counts.get(cid, 0) for cid in cyc)
        from epneu_rt.record.fields import FLAG_FAULTED, FLAG_SAFE_STOP

        stream = open_cycles(mcap_path)
        u_P_all, flag_all = [], []
        for b in stream.batches(("u_P", "flags")):
            u_P_all.extend(float(x) for x in b[:, 0])
            flag_all.extend(int(x) for x in b[:, 1])
        stop = [(f & FLAG_SAFE_STOP) != 0 for f in flag_all]
        # the control cycles that sent a command (a faulted cycle sends the safe value, flagged safe)
        u_P_rec = [u for u, f, s in zip(u_P_all, flag_all, stop) if not s and (f & FLAG_FAULTED) == 0]
        n_stop = sum(stop)
        check("MCAP readable, one cycle message per cycle and the final safe write",
              n == (cycles or 0) + 1 and len(u_P_all) == n and not stream.truncated and bool(stop) and stop[-1]
              and n_stop == 1 and u_P_all[-1] == 0.0,
              f"{n} messages, {len(u_P_all)} read, truncated={stream.truncated}, stop rows {n_stop}")
        result["mcap"] = {"path": mcap_path, "size_bytes": os.path.getsize(mcap_path), "cycle_messages": n}
    except Exception as exc:  # noqa: BLE001 - report, do not crash the checker
        check("MCAP readable", False, f"{type(exc).__name__}: {exc}")
        u_P_rec = None

    # --- the wire, decoded by cantools ---------------------------------------------------
    db = cantools.database.load_file(args.dbc)
    drop_totals: list[int] = []
    try:
        frames = parse_candump(os.path.join(out, "candump.log"), drop_totals)
    except OSError as exc:
        check("candump.log readable", False, exc)
        frames = []
    capture_drops = max(drop_totals, default=0)
    by_id: dict[int, int] = {}
    decoded = {ids["command_p"]: [], ids["command_n"]: [], ids["sensors"]: [], ids["status"]: []}
    # the perturbation actuator (issue 27): the daemon's load command, the load node's measurement
    id_lc, id_ls = ids.get("load_command", 0x103), ids.get("load_sensor", 0x202)
    load_on = (summary or {}).get("load") is not None
    decoded[id_lc], decoded[id_ls] = [], []
    undecodable = []
    for ts, fid, ext, rtr, data in frames:
        by_id[fid] = by_id.get(fid, 0) + 1
        if ext or rtr or fid not in decoded:
            continue
        try:
            decoded[fid].append(db.decode_message(fid, data, decode_choices=True))
        except Exception as exc:  # noqa: BLE001
            undecodable.append((hex(fid), data.hex(), str(exc)))
    cmd_p, cmd_n = decoded[ids["command_p"]], decoded[ids["command_n"]]
    status, sensors = decoded[ids["status"]], decoded[ids["sensors"]]
    result["wire"] = {"frames": len(frames), "by_id": {f"{k:#x}": v for k, v in sorted(by_id.items())},
                      "undecodable": undecodable, "capture_drops": capture_drops}
    # the daemon's own count of what it sent vs what the capture holds: a shortfall within
    # candump's own drop count is capture loss; beyond it, the daemon's frames are missing
    be = (summary or {}).get("backend", {})
    sent = be.get("tx_frames")
    load_cmd, load_meas = decoded[id_lc], decoded[id_ls]
    captured = len(cmd_p) + len(cmd_n) + len(status) + len(load_cmd)
    missing = None if sent is None else sent - captured
    result["wire"]["daemon_tx_frames"] = sent
    result["wire"]["missing_from_capture"] = missing
    check("the daemon's frames are on the wire (capture loss told apart)",
          missing is not None and 0 <= missing <= capture_drops and len(cmd_p) > 0 and status,
          f"daemon sent {sent}, captured {captured} ({len(cmd_p)} P, {len(cmd_n)} N, {len(status)} status, "
          f"{len(load_cmd)} load; "
          f"{len(sensors)} sensor), candump reports {capture_drops} dropped"
          + (" (capture loss, not the daemon's)" if missing and 0 < missing <= capture_drops else ""))
    check("only the injected malformed frame is undecodable",
          len(undecodable) == 1 and undecodable[0][1] == "0102", undecodable)
    injected = {(0x201, False, False, b"\x01\x02"), (0x123, False, False, bytes.fromhex("DEADBEEF")),
                (0x201, True, False, bytes.fromhex("0011223344556677")), (0x201, False, True, b"")}
    seen = {(f[1], f[2], f[3], f[4]) for f in frames}
    check("injected frames on the wire", injected <= seen, sorted(injected - seen))
    # pairs in wire order: a P frame and the N frame after it with the same counter; a frame
    # without its partner is a gap, allowed only as far as candump dropped frames
    it_p, it_n = iter(cmd_p), iter(cmd_n)
    seq = [(fid, next(it_p) if fid == ids["command_p"] else next(it_n))
           for _ts, fid, ext, rtr, _data in frames
           if not ext and not rtr and fid in (ids["command_p"], ids["command_n"])]
    pairs, unpaired, i = [], 0, 0
    while i < len(seq):
        if (i + 1 < len(seq) and seq[i][0] == ids["command_p"] and seq[i + 1][0] == ids["command_n"]
                and seq[i][1]["counter"] == seq[i + 1][1]["counter"]):
            pairs.append((seq[i][1], seq[i + 1][1]))
            i += 2
        else:
            unpaired += 1
            i += 1
    bad_pairs = [(p, n) for p, n in pairs if abs(p["voltage"] + n["voltage"]) > 1e-9
                 or p["sample_counter"] != n["sample_counter"]]
    check("command pairs: u_N = -u_P, same counters", not bad_pairs and unpaired <= capture_drops,
          f"{len(pairs)} pairs, {unpaired} frames without their partner (capture drops {capture_drops})"
          + (f"; bad {bad_pairs[:3]}" if bad_pairs else ""))
    check("|u| <= 10 V on the wire", all(abs(p["voltage"]) <= 10.0 for p in cmd_p))
    gaps = sum((b["counter"] - a["counter"] - 1) % 256 for a, b in zip(cmd_p, cmd_p[1:]))
    check("command counter +1 per frame (gaps only where candump dropped)", gaps <= capture_drops,
          f"{gaps} frames missing between counters (capture drops {capture_drops})")
    states = sorted({str(s["state"]) for s in status})
    faults = sorted({str(s["fault"]) for s in status})
    check("status frames: states INIT/RUNNING/SAFE, fault NONE",
          set(states) <= {"INIT", "RUNNING", "SAFE"} and "RUNNING" in states and faults == ["NONE"],
          f"states {states}, faults {faults}")
    if u_P_rec is not None:
        wire_u = [round(p["voltage"], 3) for p in cmd_p if not p["safe"]]
        rec_u = [round(u, 3) for u in u_P_rec]
        # the recorded command of every cycle is on the wire, in order; a command the capture
        # dropped is skipped (looked for only a few frames ahead, so the rest still lines up)
        window = 8 + capture_drops
        matched, j = 0, 0
        for u in rec_u:
            for i in range(j, min(len(wire_u), j + window)):
                if abs(u - wire_u[i]) <= 0.0011:
                    matched, j = matched + 1, i + 1
                    break
        check("wire voltages = recorded u_P (cantools vs MCAP)",
              len(rec_u) > 0 and len(rec_u) - capture_drops <= matched <= len(rec_u),
              f"{matched} of {len(rec_u)} recorded cycles found in order among {len(wire_u)} wire commands"
              f" (capture drops {capture_drops})")
        result["wire"]["max_abs_u_V"] = max((abs(u) for u in wire_u), default=None)
    # --- the load, both ways (issue 27) ------------------------------------------------------------
    if load_on:
        # each cycle: the load's frame, then P and N, with one counter
        order = [(fid, d["counter"]) for (_ts, fid, ext, rtr, _data), d in zip(
            [f for f in frames if not f[2] and not f[3] and f[1] in (id_lc, ids["command_p"])],
            [x for x in _in_wire_order(frames, decoded, (id_lc, ids["command_p"]))])]
        before = sum(1 for a, b in zip(order, order[1:]) if a[0] == id_lc and b[0] == ids["command_p"] and a[1] == b[1])
        check("load command before the valves' in every cycle, one counter",
              len(cmd_p) > 0 and len(load_cmd) >= len(cmd_p) - capture_drops and before >= len(cmd_p) - capture_drops,
              f"{len(load_cmd)} load commands, {len(cmd_p)} P commands, {before} cycles load-then-P with the same counter")
        check("load measurement frames from the load node (emulator), read by the daemon",
              len(load_meas) >= (cycles or 0) - capture_drops and be.get("load_frames", 0) >= (cycles or 0) - capture_drops,
              f"{len(load_meas)} on the wire, daemon read {be.get('load_frames')}, {cycles} cycles")
        safe_load = [d for d in load_cmd if d["safe"]]
        check("the safe state sends the load 0 N (safe flag), the last load command is 0 N",
              bool(safe_load) and all(d["force"] == 0.0 for d in safe_load) and load_cmd[-1]["force"] == 0.0
              and load_cmd[-1]["safe"],
              f"{len(safe_load)} safe load frames, forces {sorted({d['force'] for d in safe_load})}, "
              f"last {load_cmd[-1] if load_cmd else None}")
        try:
            stream = open_cycles(mcap_path)
            fr, fe, fl = [], [], []
            for b in stream.batches(("f_ext_ref", "f_ext", "flags")):
                fr.extend(float(x) for x in b[:, 0])
                fe.extend(float(x) for x in b[:, 1])
                fl.extend(int(x) for x in b[:, 2])
            live = [(r, e) for r, e, f in zip(fr, fe, fl) if not f & (FLAG_FAULTED | FLAG_SAFE_STOP)]
            # each non-safe load command on the wire, with the load measurement last seen on the
            # wire before it (the daemon answers sample s once it has read it: that measurement
            # is what its cycle could read)
            answered, last_meas = [], (None, None)
            meas_it, cmd_it = iter(load_meas), iter(load_cmd)
            for _ts, fid, ext, rtr, _data in frames:
                if ext or rtr:
                    continue
                if fid == id_ls:
                    d = next(meas_it)
                    last_meas = (d["counter"], d["force"])
                elif fid == id_lc:
                    d = next(cmd_it)
                    if not d["safe"]:
                        answered.append((d["force"], d["sample_counter"]) + last_meas)
            wire_f = [round(a[0], 1) for a in answered]
            rec_f = [round(r, 1) for r, _e in live]
            matched, j, rows_to_wire = 0, 0, []
            for row, f in enumerate(rec_f):
                for i in range(j, min(len(wire_f), j + 8 + capture_drops)):
                    if abs(f - wire_f[i]) <= 0.15:
                        matched, j = matched + 1, i + 1
                        rows_to_wire.append((row, i))
                        break
            check("wire load forces = recorded f_ext_ref (cantools vs MCAP)",
                  len(rec_f) > 0 and matched >= len(rec_f) - capture_drops,
                  f"{matched} of {len(rec_f)} recorded references found in order among {len(wire_f)} wire commands")
            # The force a cycle logs is its own sample's: the load node's frame with the counter of
            # the sample the cycle answers is on the wire before the answer, and the log's f_ext is
            # its force (the DBC's 0.1 N step). A load frame that comes after the sensor frame
            # that triggers the cycle is read a cycle late, or, the last one, never (issue 27's
            # 3999 load frames for 4000 cycles): this counts it. A capture drop can hide one
            # cycle's frame (of either kind): allowed twice per dropped frame.
            own, late, other, wrong = 0, 0, 0, []
            for row, i in rows_to_wire:
                _f_ref, s, c_meas, f_meas = answered[i]
                if c_meas != s:
                    late += 1
                elif math.isfinite(live[row][1]) and abs(live[row][1] - f_meas) <= 0.051:
                    own += 1
                else:       # on the wire in time, yet not what the daemon had read (its socket's turn)
                    other += 1
                    if len(wrong) < 3:
                        wrong.append((row, live[row][1], f_meas))
            check("each cycle's measured load is its own sample's (load frame before the trigger, "
                  "MCAP f_ext = that frame)",
                  len(live) > 0 and own >= len(live) - 2 * capture_drops,
                  f"{own} of {len(live)} cycles read the load frame of the sample they answer; {late} answered "
                  f"before that frame was on the wire, {other} logged another force"
                  + (f" (row, logged, frame: {wrong})" if wrong else "")
                  + f" (capture drops {capture_drops})")
            both = [(r, e) for r, e in live if math.isfinite(r) and math.isfinite(e)]
            rms = math.sqrt(sum((e - r) ** 2 for r, e in both) / len(both)) if both else None
            result["load"] = {"rms_error_N": rms, "max_abs_ref_N": max((abs(r) for r, _ in both), default=None),
                              "cycles_measured": len(both)}
            check("Fig. 2 from the log: reference and obtained force in the cycles",
                  len(both) >= len(live) - 5 and rms is not None and fr[-1] == 0.0,
                  f"{len(both)} of {len(live)} cycles with both, rms(F_ext - F_ext,ref) = {rms} N, "
                  f"stop row f_ext_ref {fr[-1] if fr else None}")
            import subprocess
            rep_dir = os.path.join(out, "report")
            r = subprocess.run([sys.executable, "-m", "epneu_rt.report", mcap_path, "--out", rep_dir],
                               capture_output=True, text=True, timeout=300)
            check("epneu-report draws Fig. 2 (perturbation.png) from the HIL's log",
                  r.returncode == 0 and os.path.getsize(os.path.join(rep_dir, "perturbation.png")) > 0
                  and "rms(F_ext - F_ext,ref)" in r.stdout, (r.stdout + r.stderr).strip().splitlines()[-3:])
        except Exception as exc:  # noqa: BLE001 - report, do not crash the checker
            check("load in the MCAP log", False, f"{type(exc).__name__}: {exc}")

    # --- the emulator -----------------------------------------------------------------------
    try:
        emu = json.load(open(os.path.join(out, "emulator.json"), encoding="utf-8"))
        result["emulator"] = {k: emu.get(k) for k in ("mode", "samples", "command_pairs", "resends", "out_of_step",
                                                       "bad_commands", "foreign_frames", "status_frames",
                                                       "plant_time", "last_status")}
        check("emulator: no bad command frames", emu.get("bad_commands") == 0, emu.get("bad_commands"))
        # the emulator is a second receiver on the bus: every control cycle's command pair reached
        # it (the safe writes at the very end may still sit in its socket when it is stopped)
        cmd_sent = None if sent is None else sent - be.get("status_frames", 0)
        check("emulator received every control cycle's command pair",
              cycles is not None and (emu.get("command_frames") or 0) >= 2 * cycles,
              f"emulator {emu.get('command_frames')} command frames, {cycles} cycles, daemon sent {cmd_sent}")
    except (OSError, ValueError) as exc:
        check("emulator stats", False, exc)

    result["checks"] = [{"check": n, "ok": ok, "detail": d} for n, ok, d in checks]
    result["passed"] = all(ok for _n, ok, _d in checks)
    with open(os.path.join(out, "hil-result.json"), "w", encoding="utf-8") as fh:
        json.dump(result, fh, indent=1, default=str)
        fh.write("\n")
    for n, ok, d in checks:
        print(f"  [{'ok' if ok else 'FAIL'}] {n}" + (f": {d}" if d else ""))
    d = result.get("daemon", {})
    if d:
        print(f"  figures: {d['cycles']} cycles ({d['trigger']}), wall {d['wall_s']:.1f} s, "
              f"|sigma(tF)| = {d['sigma_at_tf_mm']} mm, sup after tF = {d['max_abs_sigma_after_tf_mm']} mm, "
              f"wire frames {result['wire']['frames']} {result['wire']['by_id']}")
    print(f"hil: {'PASSED' if result['passed'] else 'FAILED'} ({sum(ok for _n, ok, _d in checks)}/{len(checks)} checks)")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

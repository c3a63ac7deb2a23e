#!/usr/bin/env python3
"""Check the HIL's injected-fault run (OUT/fault, left by scripts/hil/fault): the load to 0 N.

The emulator sent a position beyond the stroke from a given plant time on, with the daemon
commanding the load. On the wire (candump, decoded by cantools against the DBC, independently
of the daemon's codec) the cause is the first sensor frame whose position is beyond
``safety.stroke_limit``; its counter is the sample k the daemon must answer safely:

* the load was being commanded (a non-zero force in the last load frame before the cause);
* the first safe load frame after the cause carries 0 N and the safe bit, and comes before the
  first safe valve frames (both at ``safety.safe_voltage``), with the same command counter: one
  cycle, the load first;
* that cycle answers sample k or k+1 (its ``sample_counter``; <= 1 cycle after the cause), with
  at most one cycle of ordinary commands between the cause and it;
* after it no load frame with a non-zero force or without the safe bit, no valve frame other
  than the safe value; a status frame reports SAFE;
* the emulator's load node ended at 0 N (it received the safe frames);
* the log names the fault: the summary's fault list, the daemon's log line and the MCAP's
  fault messages agree on its kind; the MCAP reads to its end, every faulted row and the final
  stop row at 0 V and 0 N, the rows before the fault with the load commanded;
* the daemon ended by the fault (``safety.on_fault: exit``: exit code 3).

A frame candump reports dropping (``DROPCOUNT``) could hide the order: any capture drop in the
fault run fails the order checks with that reason (a rerun tells), rather than passing blind.

    scripts/hil/check_fault.py OUT [--dbc FILE]
Exit 0 if every check passed; writes OUT/fault/fault-result.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

FAULT_KINDS = ("position_jump", "stroke_limit")   # a 0.1 m step beyond the stroke: the jump is seen first
EXIT_FAULT = 3


def wire_checks(frames, db, ids, stroke_limit, safe_voltage, capture_drops=0):
    """The checks on the wire: a list of (name, ok, detail), and the figures found."""
    checks, fig = [], {}

    def check(name, ok, detail=""):
        checks.append((name, bool(ok), str(detail)))

    id_s, id_p, id_n = ids["sensors"], ids["command_p"], ids["command_n"]
    id_lc, id_st = ids["load_command"], ids["status"]
    seq = []                        # (index, id, decoded) of the frames of interest, wire order
    for ts, fid, ext, rtr, data in frames:
        if ext or rtr or fid not in (id_s, id_p, id_n, id_lc, id_st):
            continue
        try:
            d = db.decode_message(fid, data, decode_choices=True)
        except Exception:  # noqa: BLE001 - the injected malformed frames of the main run
            continue
        seq.append((len(seq), fid, d, ts))
    cause = next((e for e in seq if e[1] == id_s and abs(e[2]["position"]) > stroke_limit), None)
    check("the injected cause on the wire: a sensor frame beyond the stroke", cause is not None,
          "none found" if cause is None else
          f"sample counter {cause[2]['counter']}, position {cause[2]['position']:.4f} m "
          f"(safety.stroke_limit {stroke_limit} m)")
    if cause is None:
        return checks, fig
    i0, k = cause[0], int(cause[2]["counter"])
    fig["cause_counter"], fig["cause_position_m"] = k, cause[2]["position"]
    before = [e for e in seq[:i0] if e[1] == id_lc and not e[2]["safe"]]
    f_before = before[-1][2]["force"] if before else None
    fig["load_before_N"] = f_before
    check("the load was commanded when the fault came (last load frame before it, N)",
          f_before is not None and abs(f_before) >= 1.0, f_before)
    after = seq[i0 + 1:]
    first_load = next((e for e in after if e[1] == id_lc and e[2]["safe"]), None)
    first_p = next((e for e in after if e[1] == id_p and e[2]["safe"]), None)
    first_n = next((e for e in after if e[1] == id_n and e[2]["safe"]), None)
    ok = (first_load is not None and first_p is not None and first_n is not None
          and first_load[2]["force"] == 0.0
          and first_p[2]["voltage"] == safe_voltage and first_n[2]["voltage"] == safe_voltage)
    check("after the cause: a safe load frame at 0 N and safe valve frames at the safe value",
          ok, f"load {first_load and first_load[2]}, P {first_p and first_p[2]}, N {first_n and first_n[2]}")
    if not ok:
        return checks, fig
    same = (first_load[0] < first_p[0] < first_n[0]
            and first_load[2]["counter"] == first_p[2]["counter"] == first_n[2]["counter"])
    check("0 N load and safe valves in the same cycle, the load frame first (one command counter)",
          same and capture_drops == 0,
          f"load frame #{first_load[0] - i0}, P #{first_p[0] - i0}, N #{first_n[0] - i0} after the cause; counters "
          f"{first_load[2]['counter']}/{first_p[2]['counter']}/{first_n[2]['counter']}"
          + (f"; candump dropped {capture_drops} frames: order not provable" if capture_drops else ""))
    late = (int(first_p[2]["sample_counter"]) - k) & 0xFF
    between = [e for e in after[:first_p[0] - i0 - 1] if e[1] == id_p and not e[2]["safe"]]
    between_load = [e for e in after[:first_load[0] - i0 - 1] if e[1] == id_lc and not e[2]["safe"]]
    fig["safe_cycles_after_cause"] = late
    check("the safe cycle answers the bad sample or the next (<= 1 cycle after the cause)",
          late <= 1 and len(between) <= 1 and len(between_load) <= 1 and capture_drops == 0,
          f"safe cycle's sample_counter {first_p[2]['sample_counter']} for the cause's {k} ({late} cycle(s) "
          f"later), {len(between)} ordinary valve and {len(between_load)} load command(s) in between")
    rest = seq[first_load[0] + 1:]
    pushing = [e[2] for e in rest if e[1] == id_lc and (e[2]["force"] != 0.0 or not e[2]["safe"])]
    n_load_after = sum(1 for e in rest if e[1] == id_lc)
    check("no non-zero load command after it (every load frame 0 N, safe bit)", not pushing,
          f"{n_load_after} load frames after the first safe one, {len(pushing)} not 0 N/safe"
          + (f": {pushing[:3]}" if pushing else ""))
    moving = [e[2] for e in seq[first_p[0] + 1:] if e[1] in (id_p, id_n)
              and (not e[2]["safe"] or e[2]["voltage"] != safe_voltage)]
    check("no valve command other than the safe value after it", not moving,
          f"{len(moving)} other" + (f": {moving[:3]}" if moving else ""))
    states = sorted({str(e[2]["state"]) for e in seq[i0:] if e[1] == id_st})
    check("a status frame after the cause reports SAFE", "SAFE" in states, f"states after the cause {states}")
    return checks, fig


def log_checks(out_dir, summary, err_text):
    """The daemon's own account: summary, log line, MCAP (fault messages and rows)."""
    checks, fig = [], {}

    def check(name, ok, detail=""):
        checks.append((name, bool(ok), str(detail)))

    faults = (summary or {}).get("faults") or []
    first = faults[0] if faults else {}
    kind = first.get("kind") if isinstance(first, dict) else None
    fig["fault"] = first
    check("the summary names the fault", kind in FAULT_KINDS, f"{faults[:2]} (expected one of {', '.join(FAULT_KINDS)})")
    check("the daemon's log names the fault", bool(kind) and f"fault at t=" in err_text and kind in err_text,
          next((ln for ln in err_text.splitlines() if "fault at t=" in ln), "no 'fault at' line"))
    try:
        from epneu_rt.record import open_cycles
        from epneu_rt.record.fields import FLAG_FAULTED, FLAG_SAFE_STOP

        stream = open_cycles(os.path.join(out_dir, "fault.mcap"))
        u, fr, fl = [], [], []
        for b in stream.batches(("u_P", "f_ext_ref", "flags")):
            u.extend(float(x) for x in b[:, 0])
            fr.extend(float(x) for x in b[:, 1])
            fl.extend(int(x) for x in b[:, 2])
        faulted = [i for i, f in enumerate(fl) if f & FLAG_FAULTED and not f & FLAG_SAFE_STOP]
        kinds = [f.get("kind") for f in stream.faults if isinstance(f, dict)]
        fig["mcap"] = {"rows": len(fl), "faulted_rows": len(faulted), "faults": kinds}
        check("the MCAP log names the fault (its fault messages)", kind is not None and kind in kinds, kinds)
        f0 = faulted[0] if faulted else None
        ok = (not stream.truncated and bool(fl) and fl[-1] & FLAG_SAFE_STOP and u[-1] == 0.0 and fr[-1] == 0.0
              and f0 is not None and all(u[i] == 0.0 and fr[i] == 0.0 for i in faulted)
              and f0 > 0 and max(abs(x) for x in fr[:f0]) > 1.0)
        check("MCAP readable to its end: faulted rows and the stop row at 0 V and 0 N, the load commanded before",
              ok, f"{len(fl)} rows, truncated={stream.truncated}, {len(faulted)} faulted from row {f0}, "
                  f"max |f_ext_ref| before {max((abs(x) for x in fr[:f0 or 0]), default=None)} N, "
                  f"last row u_P {u[-1] if u else None} f_ext_ref {fr[-1] if fr else None}")
    except Exception as exc:  # noqa: BLE001 - report, do not crash the checker
        check("MCAP readable", False, f"{type(exc).__name__}: {exc}")
    return checks, fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--dbc", default=os.path.join(ROOT, "hal", "epneu.dbc"))
    args = ap.parse_args(argv)
    out = os.path.join(args.out, "fault")

    import cantools

    from check import parse_candump
    from epneu_rt import config as config_mod

    checks: list = []
    result: dict = {"out": out}
    cfg = config_mod.load([os.path.join(ROOT, "configs", "bench.yaml")], ["load.enabled=true"])
    ids = {k: int(cfg["can"]["ids"][k]) for k in ("sensors", "command_p", "command_n", "load_command", "status")}
    stroke, safe_v = float(cfg["safety"]["stroke_limit"]), float(cfg["safety"]["safe_voltage"])

    def read(name):
        try:
            with open(os.path.join(out, name), encoding="utf-8", errors="replace") as fh:
                return fh.read()
        except OSError:
            return None

    rc = (read("fault.rc") or "?").strip()
    checks.append((f"epneu-run ended by the fault (exit code {EXIT_FAULT})", rc == str(EXIT_FAULT), f"exit {rc}"))
    try:
        summary = json.loads(read("summary.json") or "null")
    except ValueError:
        summary = None
    result["injected"] = json.loads(read("injected.json") or "null")
    drops: list[int] = []
    try:
        frames = parse_candump(os.path.join(out, "candump.log"), drops)
    except OSError as exc:
        frames = []
        checks.append(("candump.log readable", False, exc))
    db = cantools.database.load_file(args.dbc)
    c, fig = wire_checks(frames, db, ids, stroke, safe_v, max(drops, default=0))
    checks += c
    result["wire"] = dict(fig, frames=len(frames), capture_drops=max(drops, default=0))
    c, fig = log_checks(out, summary, read("daemon.err") or "")
    checks += c
    result["log"] = fig
    try:
        emu = json.loads(read("emulator.json") or "null") or {}
    except ValueError:
        emu = {}
    checks.append(("the emulator's load node ended at 0 N (it received the safe load frames)",
                   emu.get("last_load_ref") == 0.0 and (emu.get("load_safe_commands") or 0) >= 1,
                   f"last reference {emu.get('last_load_ref')} N, {emu.get('load_safe_commands')} safe load "
                   f"frames received, largest |reference| {emu.get('load_max_abs_ref')} N"))
    result["checks"] = [{"check": n, "ok": ok, "detail": d} for n, ok, d in checks]
    result["passed"] = all(ok for _n, ok, _d in checks)
    if os.path.isdir(out):
        with open(os.path.join(out, "fault-result.json"), "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=1, default=str)
            fh.write("\n")
    for n, ok, d in checks:
        print(f"  [{'ok' if ok else 'FAIL'}] {n}" + (f": {d}" if d else ""))
    print(f"hil-fault: {'PASSED' if result['passed'] else 'FAILED'} ({sum(ok for _n, ok, _d in checks)}/{len(checks)} checks)")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Check the serve part of a HIL run (scripts/hil/serve filled OUT/serve): the daemon exited 0
after `shutdown`; two experiments ran in its one life, each with its own readable MCAP (one
message per cycle, as many as its summary counts) and summary, no faults, the second with its
override (tF = 1.5 s); the refused start changed nothing; transitions counted.

    scripts/hil/check_serve.py OUT
Exit 0 if every check passed; writes OUT/serve/result.json.
"""
from __future__ import annotations

import json
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)


def main(argv=None) -> int:
    out = os.path.join((argv or sys.argv[1:])[0], "serve")
    checks = []

    def check(name, ok, detail=""):
        checks.append((name, bool(ok), str(detail)))

    def read(name, default=""):
        try:
            with open(os.path.join(out, name), encoding="utf-8", errors="replace") as fh:
                return fh.read()
        except OSError:
            return default

    rc = read("serve.rc", "missing").strip()
    check("daemon exited 0 after shutdown", rc == "0", f"exit {rc}; {read('daemon.err')[-300:]}")
    ctl = read("ctl.log")
    want = ["epneu-ctl start --duration", "epneu-ctl wait -> 0"]
    check("epneu-ctl start and wait succeeded twice", ctl.count(" -> 0") >= 6 and all(w in ctl for w in want), ctl)
    check("a bad override refused (exit 2)", "epneu-ctl start --set controller.tf=abc -> 2" in ctl, ctl)
    try:
        st = json.loads(read("status.json"))
    except ValueError:
        st = {}
    last = st.get("last") or {}
    check("status after the experiments: idle, last e002", st.get("state") == "idle" and last.get("experiment") == "e002",
          json.dumps(st)[:300])
    tr = st.get("transitions") or {}
    check("four transitions counted", tr.get("count") == 4, tr)
    from epneu_rt.record import read_cycles

    summaries = sorted(f for f in os.listdir(out) if f.endswith(".summary.json")) if os.path.isdir(out) else []
    check("two experiment summaries", len(summaries) == 2, summaries)
    mcaps = set()
    result = {"transitions": tr, "experiments": []}
    for i, name in enumerate(summaries, 1):
        s = json.loads(read(name))
        rec = s.get("record") or {}
        path = rec.get("path")
        mcaps.add(path)
        check(f"e00{i}: id in its name and summary", f"-e00{i}." in name and s.get("serve", {}).get("experiment") == f"e00{i}",
              name)
        check(f"e00{i}: no faults, ended by its duration", not s["faults"] and s["stop_reason"] == "duration",
              (s["faults"], s["stop_reason"]))
        try:
            log = read_cycles(path)
            n = len(log)
            check(f"e00{i}: its MCAP readable, one message per cycle", n == s["timing"]["cycles"] > 0 and not log.truncated,
                  f"{n} rows, {s['timing']['cycles']} cycles")
        except Exception as exc:  # noqa: BLE001 - the check reports it
            check(f"e00{i}: its MCAP readable", False, f"{path}: {exc}")
        result["experiments"].append({"summary": name, "mcap": path, "cycles": s["timing"]["cycles"],
                                      "messages": rec.get("messages", 0),
                                      "tf": (s.get("design") or {}).get("tf"),
                                      "transition_in_missed_cycles": s["serve"].get("transition_in_missed_cycles")})
    check("two distinct MCAP files", len(mcaps) == 2 and None not in mcaps, mcaps)
    # the live view's process (one for the daemon's life): every experiment's cycle messages
    # reached it from the experiments' writers (no client is connected here; it publishes them)
    err = read("daemon.err")
    m = re.search(r"live view stopped: (\d+) cycle messages received, (\d+) published", err)
    recorded = sum(e["messages"] for e in result["experiments"])
    check("live view: one process for the daemon's life, every recorded cycle forwarded to it",
          "live view: ws://" in err and m is not None and int(m.group(1)) == int(m.group(2)) == recorded,
          f"{m.group(0) if m else 'no live-view summary line'}; {recorded} recorded")
    if len(result["experiments"]) == 2:
        check("e002 ran with its override tF = 1.5 s", result["experiments"][1]["tf"] == 1.5, result["experiments"][1])
    result["checks"] = [{"name": n, "ok": ok, "detail": d} for n, ok, d in checks]
    # no OUT/serve (the VM stopped before it): beside it in OUT, not in the working directory
    where = os.path.join(out, "result.json") if os.path.isdir(out) else os.path.join(os.path.dirname(out), "serve-result.json")
    with open(where, "w", encoding="utf-8") as fh:
        json.dump(result, fh, indent=2)
    for n, ok, d in checks:
        print(f"hil-serve: {'PASS' if ok else 'FAIL'} {n}" + ("" if ok else f": {d[:400]}"))
    bad = sum(not ok for _, ok, _ in checks)
    print(f"hil-serve: {len(checks) - bad}/{len(checks)} checks passed; transitions: {tr}")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

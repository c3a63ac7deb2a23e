"""``epneu-ctl``: talk to a serving daemon (``epneu-run --serve``) over its control socket.

::

    epneu-ctl [--socket PATH] [--json] status | start [--set k=v ...] [--duration S] | stop
              | reset | shutdown | wait [--timeout S]

One line per reply (``--json``: the daemon's raw JSON reply). Exit codes, as ``epneu-run``'s:
0 done; 2 refused or bad input (the reason on stderr); 3 the daemon is faulted, or the
experiment waited for / stopped ended with a fault; 4 that experiment's log is incomplete (the
recording failed, rows dropped or lost: ``stop``, ``wait``, and ``status`` for the running or
last experiment), a fault's 3 first; 1 no daemon answered at the socket, or it stayed busy.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from .serve_client import Busy, NoDaemon, request

EXIT_OK, EXIT_NO_DAEMON, EXIT_REFUSED, EXIT_FAULT, EXIT_INCOMPLETE = 0, 1, 2, 3, 4
DEFAULT_SOCKET = "runs/control.sock"   # config.ServeSection.socket's default


def _fmt_fault(f) -> str:
    if not f:
        return "none"
    exp = (f.get("detail") or {}).get("experiment") if isinstance(f.get("detail"), dict) else None
    return f"{f['kind']} at t = {f['t']:.3f} s" + (f" of experiment {exp}" if exp else "")


def _fmt_log(r: dict) -> str:
    """What a finished experiment's reply says about its log."""
    if r.get("log_complete", True):
        return ""
    rec = r.get("record") or {}
    fail = (rec.get("failure") or {}).get("reason") or rec.get("error")
    return (f"; LOG INCOMPLETE ({rec.get('dropped', 0) or 0} rows dropped, {rec.get('lost', 0) or 0} lost"
            + (f": {fail}" if fail else "") + ")")


def line(kind: str, r: dict) -> str:
    """The one line a reply prints."""
    if not r.get("ok"):
        return f"refused ({r.get('state')}): {r.get('reason')}"
    if kind == "status":
        st = r["state"]
        out = f"{st}"
        e = r.get("experiment")
        if e:
            dur = f"/{e['duration']:g}" if e.get("duration") else ""
            out += f": experiment {e['id']} t = {e['t']:.1f}{dur} s, {e['mcap']}"
            if e.get("record_failure"):
                out += f"; RECORDING FAILED: {e['record_failure'].get('reason')} (log incomplete)"
        if st == "faulted":
            out += f": fault {_fmt_fault(r.get('fault'))} (epneu-ctl reset clears it)"
        b = r.get("bench")
        if b:
            out += (f"; y = {b['position'] * 1e3:.2f} mm, p_P = {b['p_P'] / 1e5:.3f} bar, p_N = {b['p_N'] / 1e5:.3f}"
                    f" bar, u_P = {b['u_P']:.3f} V, u_N = {b['u_N']:.3f} V")
        last = r.get("last")
        if last and not e:
            out += (f"; last experiment {last['experiment']} ({last['stop_reason']}, faults: "
                    f"{_fmt_fault(last.get('fault'))}{_fmt_log(last)})")
        tr = r.get("transitions") or {}
        live = r.get("live")
        out += f"; live view {live['url']}" + (" (services)" if live.get("services") else "") if live else ""
        return out + f"; {r.get('cycles', 0)} cycles, max {tr.get('max_missed_cycles')} missed in a transition"
    if kind == "start":
        return (f"started experiment {r['experiment']} (tF = {r['design']['tf']:g} s, duration "
                f"{r['duration']:g} s{' = until stopped' if not r['duration'] else ''}): {r['mcap']}")
    if kind in ("stop", "wait"):
        return (f"experiment {r.get('experiment')} ended ({r.get('stop_reason')}): {r.get('cycles')} cycles, "
                f"faults: {_fmt_fault(r.get('fault'))}; log {r.get('mcap')}, summary {r.get('summary')}"
                + _fmt_log(r))
    if kind == "reset":
        return f"reset: {r['state']}"
    if kind == "shutdown":
        return "shutting down"
    return json.dumps(r)


def parse_args(argv):
    p = argparse.ArgumentParser(prog="epneu-ctl", description=__doc__.splitlines()[0])
    p.add_argument("--socket", default=os.environ.get("EPNEU_SOCKET", DEFAULT_SOCKET),
                   help=f"the daemon's control socket (serve.socket; default $EPNEU_SOCKET or {DEFAULT_SOCKET})")
    p.add_argument("--json", action="store_true", help="print the raw JSON reply")
    common = argparse.ArgumentParser(add_help=False)   # the options also after the command
    common.add_argument("--socket", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="the daemon's state", parents=[common])
    st = sub.add_parser("start", help="start an experiment (arming check first)", parents=[common])
    st.add_argument("--set", action="append", default=[], metavar="dotted.key=value",
                    help="override a configuration key for this experiment (as epneu-run --set); repeatable")
    st.add_argument("--duration", type=float, help="the experiment's length in s (0 = until stopped)")
    sub.add_parser("stop", parents=[common], help="stop the running experiment safely")
    sub.add_parser("reset", parents=[common], help="clear a latched fault")
    sub.add_parser("shutdown", parents=[common], help="stop the daemon (a running experiment is stopped safely first)")
    w = sub.add_parser("wait", parents=[common], help="wait until the running experiment ends")
    w.add_argument("--timeout", type=float, default=0.0, help="give up after S seconds (0 = never)")
    return p.parse_args(argv)


def _incomplete(result) -> bool:
    return bool(result) and result.get("log_complete") is False


def _code(kind: str, r: dict) -> int:
    if not r.get("ok"):
        return EXIT_FAULT if r.get("state") == "faulted" else EXIT_REFUSED
    if r.get("state") == "faulted" or (kind in ("stop", "wait") and r.get("faults")):
        return EXIT_FAULT
    if kind in ("stop", "wait") and _incomplete(r):
        return EXIT_INCOMPLETE
    if kind == "status":
        e = r.get("experiment")
        if (e and e.get("record_failure")) or (not e and _incomplete(r.get("last"))):
            return EXIT_INCOMPLETE
    return EXIT_OK


def _wait(path: str, timeout: float) -> tuple[dict, dict]:
    """Poll ``status`` until no experiment is arming, running or stopping; the reply to print
    is the last experiment's result."""
    t_end = time.monotonic() + timeout if timeout > 0 else None
    while True:
        st = request(path, {"request": "status"})
        if st.get("state") not in ("arming", "running", "stopping"):
            last = st.get("last")
            if last is None:
                return st, {"ok": False, "state": st.get("state"), "reason": "no experiment has run"}
            return st, {"ok": True, "state": st.get("state"), **last}
        if t_end is not None and time.monotonic() > t_end:
            return st, {"ok": False, "state": st.get("state"), "reason": f"still {st.get('state')} after {timeout:g} s"}
        time.sleep(0.2)


def main(argv=None) -> int:
    try:
        args = parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:   # argparse: 2 for bad usage, 0 for --help
        return int(exc.code or 0)
    kind = args.command
    try:
        if kind == "wait":
            _, r = _wait(args.socket, args.timeout)
        else:
            req = {"request": kind}
            if kind == "start":
                req["set"] = args.set
                if args.duration is not None:
                    req["duration"] = args.duration
            r = request(args.socket, req)
    except Busy as exc:
        print(f"epneu-ctl: busy: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except NoDaemon as exc:
        print(f"epneu-ctl: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except (OSError, ValueError) as exc:
        print(f"epneu-ctl: {args.socket}: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    text = json.dumps(r) if args.json else line(kind, r)
    out = sys.stdout if (r.get("ok") or args.json) else sys.stderr
    try:
        print(text, file=out, flush=True)
    except BrokenPipeError:   # `epneu-ctl status | true`: the reader left; the exit code still says it
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), out.fileno())   # no second error at exit's flush
        except OSError:
            pass
    return _code(kind, r)


if __name__ == "__main__":
    sys.exit(main())

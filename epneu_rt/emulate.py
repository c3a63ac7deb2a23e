"""``epneu-emulator``: the bench emulator (:mod:`epneu_rt.sim.emulator`) as a command.

    epneu-emulator --config configs/bench.yaml --set can.channel=vcan0 \\
        [--lockstep] [--duration S] [--idle-exit S] [--stats FILE.json]
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

import can

from . import config as config_mod
from .errors import ConfigError
from .sim.emulator import BenchEmulator

log = logging.getLogger("epneu.emulator")


def _check_args(args) -> str | None:
    """One line naming the bad argument, or None (a negative, zero or non-finite rate used to
    spin at full CPU for ever, or silently become 1000 Hz)."""
    import math

    def finite(v):
        return v is not None and math.isfinite(v)

    if args.rate is not None and not (finite(args.rate) and args.rate > 0):
        return f"--rate: must be a positive number of Hz, got {args.rate!r}"
    for name in ("duration", "idle_exit"):
        v = getattr(args, name)
        if not (finite(v) and v >= 0):
            return f"--{name.replace('_', '-')}: must be a finite number >= 0 (0 = never), got {v!r}"
    if not (finite(args.resend) and args.resend > 0):
        return f"--resend: must be a positive number of seconds, got {args.resend!r}"
    if args.delay < 0:
        return f"--delay: must be >= 0 periods, got {args.delay}"
    if args.stats is not None and (not args.stats or args.stats.endswith("/")):
        return f"--stats: must name a file, got {args.stats!r}"
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="epneu-emulator", description="Bench emulator: the sim plant behind the bench's CAN frames.")
    ap.add_argument("--config", action="append", metavar="FILE",
                    help="YAML configuration (the daemon's; plant, sensors, can.*); repeatable: later files "
                         "merge over earlier ones, as in epneu-run")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key")
    ap.add_argument("--lockstep", action="store_true", help="wait for the command of cycle k before sample k+1")
    ap.add_argument("--duration", type=float, default=0.0, help="plant time to run, s (0 = until stopped)")
    ap.add_argument("--idle-exit", type=float, default=0.0,
                    help="exit after this many s without commands once commands came (0 = never)")
    ap.add_argument("--rate", type=float, default=None, help="sample rate, Hz (default loop.rate_hz)")
    ap.add_argument("--resend", type=float, default=0.02, help="lockstep retransmit period, s")
    ap.add_argument("--delay", type=int, default=0,
                    help="transport delay: the valves act on the command of N periods earlier")
    ap.add_argument("--interface", help="python-can interface (default can.interface)")
    ap.add_argument("--channel", help="channel (default can.channel)")
    ap.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE",
                    help="extra keyword argument for can.Bus (value parsed as YAML), e.g. port=43114")
    ap.add_argument("--stats", help="write the final stats as JSON here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    problem = _check_args(args)
    if problem:
        print(f"epneu-emulator: {problem}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="emulator: %(levelname)s %(message)s")
    try:
        cfg = config_mod.load(args.config, args.set)
    except ConfigError as exc:
        print(f"epneu-emulator: {exc}", file=sys.stderr)
        return 2
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: stopping.append(1))
    import yaml

    opts = dict(cfg["can"]["bus_options"])
    for item in args.bus_option:
        key, _, value = item.partition("=")
        try:   # the configuration's YAML reading: duplicate keys and alias bombs refused
            opts[key.strip()] = config_mod.yaml_load(value)
        except config_mod.TooLarge as exc:
            print(f"epneu-emulator: --bus-option {key.strip()}: the value {exc.describe()}", file=sys.stderr)
            return 2
        except yaml.YAMLError as exc:
            print(f"epneu-emulator: --bus-option {key.strip()}: not valid YAML ({config_mod._yaml_problem(exc)})",
                  file=sys.stderr)
            return 2
    emu = BenchEmulator(cfg, dbc_path=config_mod.dbc_path(cfg), lockstep=args.lockstep, rate_hz=args.rate, resend_s=args.resend,
                        interface=args.interface, channel=args.channel, bus_options=opts,
                        delay=args.delay)
    try:
        emu.open()
    except (can.CanError, OSError, ValueError) as exc:
        print(f"epneu-emulator: cannot open {emu.interface} {emu.channel}: {exc}", file=sys.stderr)
        return 1
    log.info("%s on %s %s at %g Hz, DBC %s", "lockstep" if args.lockstep else "free-running",
             emu.interface, emu.channel, emu.rate_hz, emu.layout.path)
    try:
        result = emu.run(args.duration, args.idle_exit, stop=lambda: bool(stopping))
    finally:
        emu.close()
    text = json.dumps(result, indent=1, default=str)
    if args.stats:
        with open(args.stats, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    log.info("done: %d samples, %d command pairs, %d resends, %d late, plant time %.3f s",
             result["samples"], result["command_pairs"], result["resends"], result["late_commands"],
             result["plant_time"])
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``epneu-run``: parse -> load config -> one session (``epneu_rt.session``) -> summary -> exit code.

Exit codes: 0 run completed (duration reached or SIGINT/SIGTERM), 2 bad
configuration or refused arming (one line on stderr naming the key/problem),
1 the bench could not be opened or an unexpected error, 3 a fault latched
during the run (outputs went to the safe state; see the summary's ``faults``),
4 the log is incomplete: the recording failed (disk full, writer died or stuck; see
``record.on_error``) or rows were dropped (the summary's ``record``: ``rows`` = ``written`` +
``dropped`` + ``lost``). A bench fault (3) takes precedence over 4.
"""
from __future__ import annotations

import argparse
import logging
import sys

from . import __version__
from . import config as config_mod
from . import session
from .errors import ArmingError, ConfigError
from .record import RecordingError
from .runtime.locks import LockHeld
from .session import EXIT_CONFIG, EXIT_ERROR, EXIT_FAULT, EXIT_OK, EXIT_RECORD  # noqa: F401 (the codes' home)

log = logging.getLogger("epneu_rt")


def parse_args(argv):
    p = argparse.ArgumentParser(prog="epneu-run", description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", metavar="FILE",
                   help="YAML configuration (default: the embedded sim default); repeatable: later "
                        "files merge over earlier ones (e.g. --config bench.yaml --config cal.yaml)")
    p.add_argument("--duration", type=float, help="run length in s (loop.duration); 0 = until signalled")
    p.add_argument("--fast", action="store_true", help="simulated time, as fast as possible (sim backend)")
    p.add_argument("--output", help="MCAP file to record to (record.path)")
    p.add_argument("--summary", help="write the run's summary as JSON to this file")
    p.add_argument("--set", action="append", default=[], metavar="dotted.key=value",
                   help="override a configuration key (value parsed as YAML); repeatable")
    p.add_argument("--no-record", action="store_true", help="do not record (record.enabled: false)")
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    p.add_argument("--serve", action="store_true",
                   help="stay up as a bench service: safe idle loop, experiments on request (epneu-ctl)")
    p.add_argument("--quiet", action="store_true", help="only warnings and the summary")
    p.add_argument("--version", action="version", version=f"epneu-rt {__version__}")
    return p.parse_args(argv)


def config_source(args, *, output=True) -> session.ConfigSource:
    """The command line's configuration: its files, then the options' own keys, then ``--set``.
    ``output=False`` leaves ``--output`` out (serve names each experiment's log itself)."""
    sets = session.command_line_sets(duration=args.duration, fast=args.fast,
                                     output=args.output if output else None, no_record=args.no_record)
    return session.ConfigSource(None if args.config is None else tuple(args.config), (*sets, *args.set))


def main(argv=None) -> int:
    from .runtime.signals import run_entry_point   # the stop handlers first of all

    return run_entry_point(_main, argv)


def _main(argv, stop) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        cfg = config_source(args).load()
    except ConfigError as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.print_config:
        print(config_mod.dump(cfg), end="")
        return EXIT_OK
    if args.serve:   # the daemon as a bench service (epneu_rt/serve.py): its own exit codes, same meaning
        from .serve import serve_main

        return serve_main(cfg, config_source(args, output=False), stop)
    try:
        return run(cfg, args.summary, stop=stop)
    except (ConfigError, ArmingError, LockHeld) as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except RecordingError as exc:   # the writer could not start: nothing moved (outputs safe)
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_RECORD
    except Exception as exc:  # never die silently: traceback to the log, one line to the operator
        log.exception("unexpected error")
        print(f"epneu-run: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR


def run(cfg: dict, summary_path: str | None = None, stop=None) -> int:
    """One run from a validated configuration (:func:`epneu_rt.session.run_experiment`), its
    summary printed and written to ``summary_path``; returns the exit code (1 when the bench
    would not open, with one line on stderr). Raises what the session raises for exit 2 and 4."""
    try:
        summary = session.run_experiment(cfg, stop=stop, summary_path=summary_path, progress=_progress_bar)
    except session.BenchUnavailable as exc:
        print(f"epneu-run: {exc}", file=sys.stderr)
        return EXIT_ERROR
    session.print_summary(summary)
    if summary_path:
        summary.write(summary_path)
    return summary.exit_code()


PROGRESS_MIN_S = 30.0   # simulated seconds: shorter fast runs end before a bar is worth it


def _progress_bar(cfg, runtime):
    """A progress bar for long fast runs on a terminal (nothing when stdout is not one): the
    loop calls it every ``progress_every`` cycles, a few microseconds per thousand cycles."""
    lc = cfg["loop"]
    if lc["mode"] != "fast" or not lc["duration"] >= PROGRESS_MIN_S or not (sys.stdout.isatty() and sys.stderr.isatty()):
        return None
    from tqdm import tqdm

    n = int(round(lc["duration"] * lc["rate_hz"]))
    bar = tqdm(total=n, unit="cycle", unit_scale=True, file=sys.stderr, desc="epneu-run --fast", leave=False)

    def update(k):
        bar.update(k + 1 - bar.n)   # tqdm limits its own redraws (mininterval)

    runtime.progress = update
    return bar


if __name__ == "__main__":
    sys.exit(main())

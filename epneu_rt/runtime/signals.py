"""Signals: every way the operator or the system asks the daemon to stop leads to the stop
path (outputs safe, log closed, summary written), at any moment, start-up and arming included.

========================  ==================================================================
signal                    what the daemon does
========================  ==================================================================
SIGINT, SIGTERM, SIGHUP,  stop request: the loop ends after the current cycle (during set-up:
SIGQUIT                   at the next stage boundary, e.g. after the arming prediction); the
                          outputs go to the safe value, the log is closed, the summary is
                          written, exit 0 (or 3 if a fault latched). A second one changes
                          nothing (the first reason is kept), also while the process exits.
SIGUSR1, SIGUSR2          ignored (logged once): they must not kill a daemon next to 7 bar
SIGPIPE                   ignored by Python (a closed stdout is an OSError, handled)
SIGKILL, SIGSTOP          cannot be handled: the log stays readable up to the last flushed
                          chunk; the servo-distributors' own command timeout must stop them
========================  ==================================================================
"""
from __future__ import annotations

import logging
import signal

log = logging.getLogger("epneu_rt.runtime.signals")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
IGNORED_SIGNALS = (signal.SIGUSR1, signal.SIGUSR2)


class StopRequest:
    """Records the first stop signal and forwards it to whatever is running (``attach``)."""

    def __init__(self):
        self.reason: str | None = None
        self._targets: list = []
        self._ignored_seen: set = set()
        self._previous: dict = {}

    @property
    def requested(self) -> bool:
        return self.reason is not None

    def install(self) -> "StopRequest":
        for s in STOP_SIGNALS:
            self._previous[s] = signal.signal(s, self._on_stop)
        for s in IGNORED_SIGNALS:
            self._previous[s] = signal.signal(s, self._on_ignored)
        return self

    def restore(self) -> None:
        """Put back the handlers ``install`` replaced (an in-process caller, e.g. a test)."""
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    def ignore_further(self) -> None:
        """The stop path is done and the process is about to exit: a late signal must not
        kill it while the interpreter shuts down (which puts the default handlers back)."""
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)

    def attach(self, target) -> None:
        """``target.request_stop(reason)`` is called on a stop signal (now, if one came)."""
        self._targets.append(target)
        if self.reason is not None:
            target.request_stop(self.reason)

    def _on_stop(self, signum, frame):
        name = signal.Signals(signum).name
        if self.reason is None:
            self.reason = name
        for t in self._targets:
            t.request_stop(self.reason)

    def _on_ignored(self, signum, frame):
        if signum not in self._ignored_seen:  # a handler must not log every time
            self._ignored_seen.add(signum)
            log.warning("%s ignored (stop with SIGTERM or SIGINT)", signal.Signals(signum).name)


def run_entry_point(body, argv=None) -> int:
    """A command's ``main``: the stop handlers go in first of all (a signal at any moment from
    here on leads to the stop path), then ``body(argv, stop)``. ``argv is None`` means the
    process's entry point, which exits next: late signals are ignored from then on; an
    in-process caller (a test) gets its handlers back."""
    stop = StopRequest().install()
    try:
        return body(argv, stop)
    finally:
        if argv is None:
            stop.ignore_further()
        else:
            stop.restore()

"""The live view's process for the daemon's life (:class:`LiveBridge`): started and watched
here, the process itself is :mod:`epneu_rt.record.bridge`."""
from __future__ import annotations

import json
import logging
import os
import select
import subprocess
import sys
import time

log = logging.getLogger("epneu_rt.serve")


class LiveBridge:
    """The live view's process for the daemon's life (:mod:`epneu_rt.record.bridge`): the
    Foxglove server, the state on /epneu/status, the requests as services; the experiments'
    writers forward their messages to it. Never needed for control: if it cannot start or
    dies, the daemon goes on (one warning line)."""

    START_TIMEOUT_S = 60.0

    def __init__(self, proc, url, services, forward):
        self.proc, self.url, self.services, self.forward = proc, url, services, forward
        self._warned = False

    @classmethod
    def start(cls, cfg, control_path):
        from ..record.bridge import forward_path, services_allowed

        lc = cfg["live"]
        services = services_allowed(lc["services"], lc["bind"])
        forward = forward_path(control_path)
        opts = {"bind": lc["bind"], "port": lc["port"], "services": services, "control": control_path,
                "forward": forward, "ppid": os.getpid()}
        # like the recorder's writer: this same source tree, installed or not
        src_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ)
        env["PYTHONPATH"] = src_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            proc = subprocess.Popen([sys.executable, "-m", "epneu_rt.record.bridge"], cwd=src_root, env=env,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
            proc.stdin.write(json.dumps(opts).encode() + b"\n")
            proc.stdin.close()
        except OSError as exc:
            log.warning("live view off: cannot start its process (%s); the daemon serves without it", exc)
            return None
        line = b""
        end = time.monotonic() + cls.START_TIMEOUT_S
        while b"\n" not in line and time.monotonic() < end:
            r, _, _ = select.select([proc.stdout], [], [], 0.5)
            if r:
                chunk = os.read(proc.stdout.fileno(), 4096)
                if not chunk:
                    break
                line += chunk
        words = line.decode(errors="replace").split()
        if not words or words[0] != "READY":
            log.warning("live view off: its process did not start (%s); the daemon serves without it",
                        " ".join(words) or "no answer")
            cls._end(proc)
            return None
        url = words[1]
        log.info("live view: %s (Foxglove: Open connection, Foxglove WebSocket; services %s; docs/live.md)",
                 url, "on" if services else "off")
        return cls(proc, url, services, forward)

    def alive(self) -> bool:
        if self.proc.poll() is None:
            return True
        if not self._warned:
            self._warned = True
            log.warning("live view: its process ended (exit %s); the daemon goes on without it", self.proc.returncode)
        return False

    @staticmethod
    def _end(proc, timeout=3.0):
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()

    def close(self):
        self._end(self.proc)

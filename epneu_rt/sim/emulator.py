"""Bench emulator: the ``sim`` backend's plant behind the bench's CAN frames.

It plays the sensor node, the two servo-distributors and, with ``load.enabled``, the
perturbation actuator's node: receives the command frames (``can.ids.command_p``/
``command_n``; ``can.ids.load_command``: the load's force reference, applied through the
load model ``plant.load_actuator`` from the next period on), integrates the plant
(:class:`hal.sim.SimBackend`, so the same model, sensors, disturbance and
``sim.faults`` as the sim backend), sends sensor frames (``can.ids.sensors``),
and, with the load, a load measurement frame (``can.ids.load_sensor``: the force the
load model applies) right before each (the sensor frame is the daemon's trigger: its cycle
then reads the force of its own sample), with the layout of the DBC (``can.dbc``). Sample k is taken at plant time
``k / rate`` (``loop.rate_hz`` unless ``--rate``); the command pair answering
sample k (its ``sample_counter`` echoes k mod 256) governs ``[t_k, t_k+1)``.

Two modes:

* free-running (default): one sensor frame per period on the wall clock
  (absolute deadlines); the latest command pair received before a tick is
  applied from the previous sample on; a period without a fresh pair is
  counted as ``late_commands`` (the previous command is held, like a real
  valve).
* lockstep (``--lockstep``): sends sample k, waits for the command pair that
  echoes k, then advances the plant and sends sample k+1, so a run does not
  depend on the host's speed. While it waits, it retransmits sample k every
  ``--resend`` s with the same bytes, its load frame first (the daemon counts
  those as ``duplicate_samples``, not as faults), which also covers a daemon
  that starts after the emulator.

``--delay N`` adds a transport delay of N periods between a command's arrival
and the valves acting on it (lockstep or free-running), to measure how much
sensor-to-actuation delay the controller tolerates.

Limits: one bus, one plant; ``dropout`` faults of the sim leave a gap in the
counter (the node stays silent), in lockstep the plant then runs on without
waiting; status frames from the daemon are only counted and remembered.

    epneu-emulator --config configs/bench.yaml --set can.channel=vcan0 \\
        [--lockstep] [--duration S] [--idle-exit S] [--stats FILE.json]
"""
from __future__ import annotations

import logging
import math
import time

import can

from hal import can_codec, locate_dbc

log = logging.getLogger("epneu.emulator")


class BenchEmulator:
    """The emulated bench on one python-can bus.

    ``plant`` is anything with the backend contract (open/read/write/close);
    default :class:`hal.sim.SimBackend` built from ``cfg``.
    """

    def __init__(self, cfg: dict, *, lockstep: bool = False, rate_hz: float | None = None,
                 resend_s: float = 0.02, plant=None, interface: str | None = None,
                 channel: str | None = None, bus_options: dict | None = None, delay: int = 0,
                 dbc_path: str | None = None):
        c = cfg["can"]
        self.delay = int(delay)
        self._delayed = [(0.0, 0.0)] * self.delay
        self.bus_options = dict(c["bus_options"] if bus_options is None else bus_options)
        self.interface = interface or c["interface"]
        self.channel = channel or c["channel"]
        self.id_cmd_p, self.id_cmd_n = c["ids"]["command_p"], c["ids"]["command_n"]
        self.id_sensors, self.id_status = c["ids"]["sensors"], c["ids"]["status"]
        self.layout = can_codec.load(locate_dbc(c["dbc"]) if dbc_path is None else dbc_path)
        self.c_sensors = self.layout[can_codec.SENSORS]
        self.c_cmd = {self.id_cmd_p: self.layout[can_codec.CMD_P], self.id_cmd_n: self.layout[can_codec.CMD_N]}
        self.c_status = self.layout[can_codec.STATUS]
        self.load_enabled = bool(cfg["load"]["enabled"])
        if self.load_enabled:
            self.id_load_cmd, self.id_load_sensor = c["ids"]["load_command"], c["ids"]["load_sensor"]
            self.c_load_cmd = self.layout[can_codec.LOAD_CMD]
            self.c_load_sensor = self.layout[can_codec.LOAD_SENSOR]
        self.f_load = 0.0               # the load's force reference received last, N (0 = safe)
        self.rate_hz = float(rate_hz or cfg["loop"]["rate_hz"])
        self.dt = 1.0 / self.rate_hz
        self.lockstep = lockstep
        self.resend_s = float(resend_s)
        self._last_send = 0.0
        if plant is None:
            from hal.sim import SimBackend

            from .world import world_from_config
            plant = SimBackend(world_from_config(cfg), self.dt)
        self.plant = plant
        self.bus: can.BusABC | None = None
        self.k = 0
        self.u = [0.0, 0.0]             # u_P, u_N in force
        self._got = {}                  # id -> (voltage, sample_counter, safe) received since last tick
        self._frame = None              # bytes of the sensor frame last sent
        self._load_frame = None         # bytes of the load measurement frame last sent
        self._last_cmd_counter = {}
        self.status = None              # last decoded status frame (dict)
        self.stats = dict.fromkeys((
            "sensor_frames", "resends", "command_frames", "command_pairs", "late_commands",
            "out_of_step", "bad_commands", "command_counter_jumps", "status_frames", "foreign_frames",
            "error_frames", "tx_failures", "safe_commands", "overruns", "load_command_frames",
            "load_safe_commands", "load_sensor_frames", "load_bad_commands", "load_resends"), 0)
        self.load_max_abs_ref = 0.0     # the largest |reference| received, N
        self.first_command_wall = None
        self.last_command_wall = None

    # --- bus ---------------------------------------------------------------------
    def open(self) -> None:
        self.bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False,
                           **self.bus_options)
        self.plant.open()
        self.k = 0
        self.t = 0.0
        self.m = self.plant.read(0.0)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        self.plant.close()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _send_frame(self, data: bytes, arbitration_id: int | None = None) -> None:
        self._last_send = time.monotonic()
        aid = self.id_sensors if arbitration_id is None else arbitration_id
        try:
            self.bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False), timeout=0.01)
        except can.CanError as exc:
            self.stats["tx_failures"] += 1
            log.debug("sensor frame not sent: %s", exc)

    def send_sample(self) -> None:
        """Send the current sample ``self.m`` as sample ``self.k``."""
        m = self.m
        pos = m.position if math.isfinite(m.position) else 0.8388607  # NaN: far out of range
        self._frame = self.c_sensors.encode(pos, m.p_P, m.p_N, self.k & 0xFF)
        if self.load_enabled:
            # The load's frame of sample k goes out BEFORE the sensor frame: the sensor frame is
            # the daemon's trigger (loop.trigger sensor_frame), and one socket's frames arrive in
            # order, so the cycle that wakes on sample k has sample k's force already queued.
            # Sent after it (as before), a daemon quicker than this node's second send read
            # sample k-1's force in cycle k, and the last cycle's load frame was never read:
            # the HIL's 3999 load frames for 4000 cycles (docs/hil.md).
            force = m.load_force if math.isfinite(m.load_force) else 0.0
            self._load_frame = self.c_load_sensor.encode(force, self.k & 0xFF)
            self._send_frame(self._load_frame, self.id_load_sensor)
            self.stats["load_sensor_frames"] += 1
        self._send_frame(self._frame)
        self.stats["sensor_frames"] += 1

    def resend(self) -> None:
        """Retransmit sample k (lockstep, while waiting for its answer): the load's frame too,
        first, with the same bytes, so that a daemon that arms for longer than its
        ``can.stale_after_s`` still gets a fresh force with the sample it answers."""
        if self._frame is not None:
            if self.load_enabled and self._load_frame is not None:
                self._send_frame(self._load_frame, self.id_load_sensor)
                self.stats["load_resends"] += 1
            self._send_frame(self._frame)
            self.stats["resends"] += 1

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.stats["error_frames"] += 1
            return
        aid = msg.arbitration_id
        codec = self.c_cmd.get(aid)
        if codec is not None and not msg.is_extended_id:
            self.stats["command_frames"] += 1
            if len(msg.data) != codec.length:
                self.stats["bad_commands"] += 1
                return
            voltage, counter, sample_counter, safe = codec.decode(msg.data)
            last = self._last_cmd_counter.get(aid)
            if last is not None and (counter - last) & 0xFF != 1:
                self.stats["command_counter_jumps"] += 1
            self._last_cmd_counter[aid] = counter
            self.stats["safe_commands"] += safe
            self._got[aid] = (voltage, sample_counter, safe)
            now = time.monotonic()
            self.last_command_wall = now
            if self.first_command_wall is None:
                self.first_command_wall = now
        elif self.load_enabled and aid == self.id_load_cmd and not msg.is_extended_id:
            self.stats["load_command_frames"] += 1
            if len(msg.data) != self.c_load_cmd.length:
                self.stats["load_bad_commands"] += 1
                return
            force, _counter, _sample_counter, safe = self.c_load_cmd.decode(msg.data)
            self.stats["load_safe_commands"] += safe
            self.f_load = 0.0 if safe else force
            if abs(self.f_load) > self.load_max_abs_ref:
                self.load_max_abs_ref = abs(self.f_load)
        elif aid == self.id_status and not msg.is_extended_id and len(msg.data) == self.c_status.length:
            self.stats["status_frames"] += 1
            self.status = self.c_status.decode_dict(msg.data)
        else:
            self.stats["foreign_frames"] += 1

    def poll(self, timeout: float) -> None:
        """Receive frames for up to ``timeout`` s (returns at the first frame); then drain."""
        msg = self.bus.recv(timeout)
        while msg is not None:
            self._handle(msg)
            msg = self.bus.recv(0.0)

    def _pair_for(self, k: int):
        """The command pair answering sample k, if both halves have arrived."""
        p = self._got.get(self.id_cmd_p)
        n = self._got.get(self.id_cmd_n)
        if p is None or n is None:
            return None
        if p[1] != (k & 0xFF) or n[1] != (k & 0xFF):
            return None
        return p[0], n[0]

    def advance(self, u_P: float, u_N: float) -> None:
        """Apply (u_P, u_N) from sample k on, step the plant one period, take sample k+1.

        With ``delay`` > 0 the valves act on the command received ``delay`` periods earlier
        (a transport delay, to measure the controller's margin)."""
        if self.delay:
            self._delayed.append((u_P, u_N))
            u_P, u_N = self._delayed.pop(0)
        if self.load_enabled:       # the load model's reference, held from sample k on like u
            self.plant.write(u_P, u_N, self.t, self.f_load)
        else:
            self.plant.write(u_P, u_N, self.t)
        self.u = [u_P, u_N]
        self.k += 1
        self.t = self.k * self.dt
        prev_seq = self.m.seq
        self.m = self.plant.read(self.t)
        self._dropout = self.m.seq == prev_seq

    # --- modes ---------------------------------------------------------------------
    def step_lockstep(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for the answer to sample k; on it, send sample k+1. True if advanced."""
        deadline = time.monotonic() + timeout
        while True:
            pair = self._pair_for(self.k)
            if pair is not None:
                self._got.clear()
                self.stats["command_pairs"] += 1
                self.advance(*pair)
                while self._dropout:          # the node is silent: no frame, nothing to wait for
                    self.advance(*self.u)
                self.send_sample()
                return True
            now = time.monotonic()
            # resend on the node's own clock (the last send), not per call: with resend_s >= the
            # call's timeout a per-call timer never fired and the sample went stale while the
            # daemon was still arming
            next_resend = self._last_send + self.resend_s
            if now >= next_resend:
                self.resend()
                next_resend = now + self.resend_s
            if now >= deadline:
                return False
            self.poll(max(0.0, min(deadline, next_resend) - now))
            for aid in [a for a, v in self._got.items() if v[1] != (self.k & 0xFF)]:
                del self._got[aid]            # answers another sample: not ours, drop
                self.stats["out_of_step"] += 1

    def run(self, duration: float = 0.0, idle_exit: float = 0.0, stop=lambda: False) -> dict:
        """Run until ``duration`` s of plant time (0 = no limit), ``idle_exit`` s without any command
        once commands have come (0 = never), or ``stop()``. Returns the stats."""
        self._dropout = False
        self.send_sample()
        started = time.monotonic()
        if self.lockstep:
            while not stop():
                if duration and self.t >= duration - 1e-9:
                    break
                if not self.step_lockstep(0.1):
                    if self._idle(idle_exit, started):
                        break
        else:
            deadline = time.monotonic()
            while not stop():
                if duration and self.t >= duration - 1e-9:
                    break
                deadline += self.dt
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self.poll(left)
                pair = self._pair_for(self.k)
                if pair is not None:
                    self.stats["command_pairs"] += 1
                    u_P, u_N = pair
                else:
                    # late: a period without a fresh pair while the daemon is sending
                    if self.last_command_wall is not None and time.monotonic() - self.last_command_wall < 10 * self.dt:
                        self.stats["late_commands"] += 1
                    p, n = self._got.get(self.id_cmd_p), self._got.get(self.id_cmd_n)
                    u_P = p[0] if p else self.u[0]
                    u_N = n[0] if n else self.u[1]
                self._got.clear()
                self.advance(u_P, u_N)
                if not self._dropout:
                    self.send_sample()
                if self._idle(idle_exit, started):
                    break
                if time.monotonic() - deadline > 0.1:   # fell far behind: resynchronise, count
                    self.stats["overruns"] += 1
                    deadline = time.monotonic()
        return self.summary()

    def _idle(self, idle_exit: float, started: float) -> bool:
        """No command for ``idle_exit`` s since the last one (or 10x that since start if none came)."""
        if not idle_exit:
            return False
        if self.last_command_wall is None:
            return time.monotonic() - started > 10 * idle_exit
        return time.monotonic() - self.last_command_wall > idle_exit

    def summary(self) -> dict:
        return {"mode": "lockstep" if self.lockstep else "free", "interface": self.interface,
                "channel": self.channel, "samples": self.k + 1, "plant_time": self.t,
                "last_u": list(self.u), "last_status": self.status, "last_load_ref": self.f_load,
                "load_max_abs_ref": self.load_max_abs_ref, **self.stats}

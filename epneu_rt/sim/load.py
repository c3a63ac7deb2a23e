"""The perturbation actuator of the twin: how F_ext reaches the carriage (issue 27).

The bench's second actuator pushes the carriage with the force F_ext of eq. (1); its own
controller (the vendor's PID) tracks a force reference F_ext,ref. ``plant.load_actuator``:

* ``ideal``: F_ext is the reference exactly (today's plant: the disturbance section, or the
  commanded reference held over each period).
* ``pid_cylinder``: a pneumatic cylinder on the carriage, force-controlled by a PI(D) loop
  through a servo-valve. States: the valve's opening ``c`` (V, first order at
  ``valve_bandwidth_hz``, limited to +-``valve_limit``), the PID's integral, and the force
  F = S_l (p_1 - p_2) it applies::

      dF/dt = force_per_volt_s * c + stiffness * v        (v: the carriage's velocity)
      c_cmd = kp e + ki int(e) + kd de/dt,   e = F_ref - F   (c_cmd clamped, anti-windup)

  ``force_per_volt_s`` is the rate of force build-up per volt of opening (its chambers filled
  and emptied by the valve), ``stiffness`` the load cylinder's air spring, which the
  carriage's own motion compresses (F_ext acts towards -y in eq. (1): a carriage moving
  towards +y compresses the load's pushing chamber, F_ext grows): the force lags its
  reference and the main actuator's motion pushes it off. The rod and piston add ``rod_mass`` to the carriage and their seals
  ``seal_friction`` (Coulomb) to its friction (epneu_rt.sim.world.plant_from_config).

Values and their sources: docs/load_actuator.md. The model is integrated once per loop
period (explicit Euler in ``substeps`` pieces, the carriage's velocity held over the period:
the force loop is two decades slower than the step), and the plant sees the force as a
ramp from its value at the period's start to its value at the end
(:meth:`epneu_rt.sim.plant.Disturbance.set_ramp`).
"""
from __future__ import annotations

import math

KINDS = ("ideal", "pid_cylinder")


class LoadModel:
    """The base of the load models: ``force``, the force now (N); ``reset(force)``;
    ``step(duration, reference, velocity)``, the force at the end. Compiled (load.pxd), the
    world's calls into a model are C calls with C doubles."""

    kind = ""

    def reset(self, force: float = 0.0) -> None:
        raise NotImplementedError(f"{type(self).__name__} has no reset()")

    def step(self, duration: float, reference: float, velocity: float) -> float:
        raise NotImplementedError(f"{type(self).__name__} has no step()")


class IdealLoad(LoadModel):
    """F_ext = the reference, held."""

    kind = "ideal"

    def __init__(self):
        self.force = 0.0

    def reset(self, force: float = 0.0) -> None:
        self.force = float(force)

    def step(self, duration: float, reference: float, velocity: float) -> float:
        self.force = reference
        return self.force


class PidCylinderLoad(LoadModel):
    """The load cylinder and its vendor PID (module doc). ``section``: the
    ``plant.load_actuator`` mapping."""

    kind = "pid_cylinder"

    def __init__(self, section, substeps: int):
        s = section
        self.kp = float(s["kp"])                        # V/N
        self.ki = float(s["ki"])                        # V/(N s)
        self.kd = float(s["kd"])                        # V s/N
        self.gain = float(s["force_per_volt_s"])        # N/s per V of opening
        self.stiffness = float(s["stiffness"])          # N/m
        self.limit = float(s["valve_limit"])            # V
        self.wv = 2.0 * math.pi * float(s["valve_bandwidth_hz"])   # rad/s; 0 = no valve lag
        self.substeps = max(1, int(substeps))
        self.reset()

    def reset(self, force: float = 0.0) -> None:
        self.force = float(force)
        self.c = 0.0            # valve opening, V
        self.integral = 0.0     # int(e) dt, N s
        self.e_last = math.nan  # for the derivative (none before the first step)

    def step(self, duration: float, reference: float, velocity: float) -> float:
        """Advance by ``duration`` s with the reference (N) and the carriage's velocity (m/s)
        held; the force at the end, N."""
        n = self.substeps
        h = duration / n
        F = self.force
        c = self.c
        integral = self.integral
        lim = self.limit
        for _ in range(n):
            e = reference - F
            de = 0.0 if self.e_last != self.e_last else (e - self.e_last) / h
            self.e_last = e
            cmd = self.kp * e + self.ki * (integral + e * h) + self.kd * de
            if cmd > lim:
                cmd = lim
            elif cmd < -lim:
                cmd = -lim
            else:
                integral += e * h           # anti-windup: integrate only while not saturated
            if self.wv > 0.0:
                a = h * self.wv
                c += (cmd - c) * (a / (1.0 + a))   # backward Euler: stable at any step
            else:
                c = cmd
            F += h * (self.gain * c + self.stiffness * velocity)
        self.force, self.c, self.integral = F, c, integral
        return F


def load_from_section(section, substeps: int):
    """The configured model (``plant.load_actuator``)."""
    kind = section["kind"]
    if kind == "ideal":
        return IdealLoad()
    if kind == "pid_cylinder":
        return PidCylinderLoad(section, substeps)
    raise ValueError(f"plant.load_actuator.kind: expected one of {', '.join(KINDS)}, got {kind!r}")

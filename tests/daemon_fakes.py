"""Test doubles for the daemon: a rigid-arm 'motor bus' with the simulator's timing (no CAN, no FMU).

Like ``beltarmd.sim``: a motor answers a command at once with the state at the present time t_k, then
the command's law (kp, kd about p_des, v_des, plus t_ff, saturated) is held for one period.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from beltarmd.io.can.motors import MotorState


class RigidArmBus:
    def __init__(self, arm, q0=None, dt=1e-3, substeps=4, torque_limit=6.0):
        self.model, self.data = arm.model, arm.model.createData()
        self.S = arm.transmission.S
        self.q = np.zeros(4) if q0 is None else np.array(q0, dtype=float)
        self.v = np.zeros(4)
        self.dt, self.substeps, self.limit = dt, substeps, torque_limit
        self.names = [m["name"] for m in arm.config["motors"]]
        self.state = MotorState.empty(4)
        self.enabled = False
        self.silent = set()            # motor indices that stop answering
        self.frames = {"enable": 0, "disable": 0, "commands": 0}
        self.zeta_applied = np.zeros(4)

        class Stats:
            missing = np.zeros(4, dtype=np.int64)
            bus_off = {"fake": 0}      # transitions into bus-off, per bus (as MotorBusStats)
        self.stats = Stats()

    def _reply(self):
        s = self.state
        s.position[:] = self.S @ self.q
        s.velocity[:] = self.S @ self.v
        s.torque[:] = self.zeta_applied
        s.fresh[:] = True
        for i in self.silent:
            s.fresh[i] = False
        s.temperature[:] = 30.0
        s.error_code[:] = 0

    def _step(self, zeta):
        self.zeta_applied[:] = zeta
        tau = self.S.T @ zeta
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            a = pin.aba(self.model, self.data, self.q, self.v, tau)
            self.v = self.v + a * h
            self.q = self.q + self.v * h

    def enable(self):
        self.frames["enable"] += 1
        self.enabled = True
        self._reply()

    def disable(self):
        self.frames["disable"] += 1
        self.enabled = False
        self._reply()

    def send_commands(self, p_des, v_des, kp, kd, t_ff):
        self.frames["commands"] += 1
        self._reply()
        mu, mu_dot = self.S @ self.q, self.S @ self.v
        zeta = kp * (np.asarray(p_des) - mu) + kd * (np.asarray(v_des) - mu_dot) + t_ff if self.enabled else np.zeros(4)
        self._step(np.clip(zeta, -self.limit, self.limit))

    def send_command(self, command):
        """The (5, 4) MIT command block of the tick record: p_des, v_des, kp, kd, t_ff rows."""
        self.send_commands(*command)

    def encode_command(self, command):
        self._encoded = command.copy()

    def transmit(self):
        self.send_commands(*self._encoded)

    def collect(self, deadline, expect=None):
        return self.state

    def bus_state(self):
        return {"can0": "ok", "can1": "ok"}

    def untrusted(self, hold_ticks, now=None):
        """As MotorBus: a silent motor is not trusted (the fake answers validly otherwise)."""
        return [(i, "no reply", False) for i in sorted(self.silent)]

    def silence_reason(self, i):
        return "no reply"

    def close(self):
        pass

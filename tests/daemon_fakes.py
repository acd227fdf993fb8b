"""Test doubles for the daemon: a rigid-arm 'motor bus' with the simulator's timing (no CAN, no FMU).

Like ``beltarmd.sim``: a motor answers a command at once with the state at the present time t_k, then
the command's law (kp, kd about p_des, v_des, plus t_ff, saturated) is held for one period.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from beltarmd.io.hardware import Health, Measurement, MotorHealth


class RigidArmBus:
    def __init__(self, arm, q0=None, dt=1e-3, substeps=4, torque_limit=6.0):
        self.model, self.data = arm.model, arm.model.createData()
        self.S = arm.transmission.S
        self.q = np.zeros(4) if q0 is None else np.array(q0, dtype=float)
        self.v = np.zeros(4)
        self.dt, self.substeps, self.limit = dt, substeps, torque_limit
        self.names = [m.name for m in arm.config.motors]
        self.state = Measurement.empty(4)
        self.valid_ticks = np.zeros(4, dtype=np.int64)
        self.enabled = False
        self.silent = set()            # motor indices that stop answering
        self.frames = {"enable": 0, "disable": 0, "commands": 0}
        self.zeta_applied = np.zeros(4)


    def _reply(self):
        s = self.state
        s.position[:] = self.S @ self.q
        s.velocity[:] = self.S @ self.v
        s.torque[:] = self.zeta_applied
        s.fresh[:] = True
        for i in self.silent:
            s.fresh[i] = False
        self.valid_ticks += 1
        self.valid_ticks[s.fresh == 0] = 0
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

    def write(self, command):
        """The (5, 4) MIT command block of the law's Command: p_des, v_des, kp, kd, t_ff rows."""
        self._encoded = command.copy()

    def flush(self):
        self.send_commands(*self._encoded)

    def read(self, deadline, expect=None):
        return self.state

    def health(self, hold_ticks):
        """As MotorBus: a silent motor is not trusted (the fake answers validly otherwise)."""
        return Health(motors=tuple(MotorHealth(name, int(self.valid_ticks[i]),
                                               "no reply" if i in self.silent else None)
                                   for i, name in enumerate(self.names)),
                      buses={"can0": "ok", "can1": "ok"}, counters={"missing": [0] * 4})

    def close(self):
        pass

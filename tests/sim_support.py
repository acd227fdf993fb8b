"""Helpers of the simulator tests (not a test module): a simulated arm and a MotorBus on fresh
`virtual` channels, and motor PD commands that hold a pose against gravity."""
from __future__ import annotations

import time
import uuid

import numpy as np
import pinocchio as pin

from beltarmd.io.can.motors import MotorBus, open_buses
from beltarmd.sim import SimulatedArm

KP = np.array([20.0, 20.0, 10.0, 10.0])     # motor PD (Nm/rad, Nms/rad): kd dt / J_rotor < 2 at 1 kHz
KD = np.array([0.05, 0.05, 0.03, 0.03])
ZEROS = np.zeros(4)


class Rig:
    def __init__(self, config, q0=(0.0, 0.0, 0.0, 0.0), **sim_kwargs):
        self.config = config
        channels = {name: f"sim-{name}-{uuid.uuid4().hex[:8]}" for name in config["buses"]}
        self.sim = SimulatedArm(config, channels=channels, initial_joint_angles=list(q0), **sim_kwargs)
        self.sim.free_run_after_s = 0.0   # pure lock-step: a loaded machine must not let the plant run ahead
        self.buses = open_buses(config, channels, "virtual")
        self.mb = MotorBus(config, self.buses)
        self.sim.start()
        self.ticks = 0

    def tick(self, p=ZEROS, v=ZEROS, kp=ZEROS, kd=ZEROS, t=ZEROS, deadline_s=0.5):
        self.ticks += 1
        self.mb.send_commands(p, v, kp, kd, t)
        return self.mb.collect(time.monotonic() + deadline_s)

    def enable(self):
        self.mb.enable()
        return self.mb.collect(time.monotonic() + 0.5)

    def wait_steps(self, n=None, timeout=2.0):
        """Wait until the plant has made ``n`` steps (default: one per tick so far); the last tick's
        step runs after its replies, so read the truth after this."""
        n = self.ticks if n is None else n
        end = time.monotonic() + timeout
        while self.sim.steps < n and time.monotonic() < end:
            time.sleep(0.0005)
        return self.sim.steps

    def close(self):
        self.mb.close()
        for bus in self.buses.values():
            bus.shutdown()
        self.sim.stop()


def gravity_hold(arm, q):
    """Motor set points and feed-forward torques that hold joint angles ``q`` with motor PD:
    zeta_ff = S^-T g(q), mu_des = S q + K_mu^-1 zeta_ff (the belts stretched by the load)."""
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), np.asarray(q, float))
    zeta_ff = arm.transmission.motor_torques(g)
    return arm.transmission.motor_angles(q) + zeta_ff / arm.K_mu, zeta_ff

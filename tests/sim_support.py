"""Helpers of the simulator tests (not a test module): a simulated arm and a MotorBus on fresh
`virtual` channels, motor PD commands that hold a pose against gravity, and the daemon's loop in
lock-step against the simulated arm (:class:`LockStep`)."""
from __future__ import annotations

import time
import uuid

import numpy as np
import pinocchio as pin

from beltarmd.control.controller import Controller
from beltarmd.daemon.loop import ControlLoop, LockStepClock
from beltarmd.io.can.motors import MotorBus, open_buses
from beltarmd.model.arm import load_arm
from beltarmd.plant.cosim import REPLY_TIMEOUT_S, _SimTruth, _SimulatedClockBus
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


class LockStep:
    """The daemon's loop, one tick per call (lock-step, as beltarm cosim runs it), against a simulated arm
    that starts at ``q0`` (default: the config's ``sim.initial_joint_angles_rad``)."""

    def __init__(self, config, q0=None, reply_timeout_s=REPLY_TIMEOUT_S):
        channels = {bus: f"trust-{bus}-{uuid.uuid4().hex[:8]}" for bus in config["buses"]}
        self.sim = SimulatedArm(config, interface="virtual", channels=channels, initial_joint_angles=None if q0 is None else list(q0))
        self.sim.free_run_after_s = 0.0
        self.buses = open_buses(config, channels, "virtual")
        self.controller = Controller(load_arm(config))
        clock = LockStepClock()
        self.bus = MotorBus(config, {n: _SimulatedClockBus(b, clock.now_s) for n, b in self.buses.items()})
        self.truth = _SimTruth(self.sim)
        self.loop = ControlLoop(self.controller, self.bus, config["control"]["rate_hz"],
                                reply_timeout_s=reply_timeout_s, truth=self.truth, clock=clock)
        self.sim.start()

    def ticks(self, n):
        for _ in range(n):
            self.truth.wait_step()
            self.loop.tick()

    def ask(self, name, args=None, max_ticks=200):
        request = self.loop.request(name, args or {})
        for _ in range(max_ticks):
            self.ticks(1)
            if request.done.is_set():
                return request.reply
        raise AssertionError(f"{name}: no answer in {max_ticks} ticks")

    def close(self):
        self.bus.close()
        for b in self.buses.values():
            b.shutdown()
        self.sim.stop()

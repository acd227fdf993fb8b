"""Helpers of the simulator tests (not a test module): the compiled simulated arm (``beltarmd.sim.host.SimHost``)
in lock-step with a MotorBus on ``unixcan`` nodes (:class:`Rig`), motor PD commands that hold a pose against
gravity, and the daemon's loop in lock-step against the simulated arm (:class:`LockStep`, as beltarm cosim
runs it). Each rig hosts its wires in a private runtime directory."""
from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np
import pinocchio as pin

from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.daemon.loop import ControlLoop
from beltarmd.daemon.realtime import LockStepClock
from beltarmd.io.can.motors import MotorBus
from beltarmd.io.can.unixcan import UnixCanBus
from beltarmd.model.arm import load_arm
from beltarmd.plant.cosim import LOCKSTEP_START_NS, REPLY_TIMEOUT_S, _LockStepHost, _LockStepMotorBus
from beltarmd.sim.host import SimHost

KP = np.array([20.0, 20.0, 10.0, 10.0])     # motor PD (Nm/rad, Nms/rad): kd dt / J_rotor < 2 at 1 kHz
KD = np.array([0.05, 0.05, 0.03, 0.03])
ZEROS = np.zeros(4)
REPLY_LEAD = 0.9                            # a tick's host clock: this much of a period after its commands


def _nodes(config, runtime_dir: str, clock) -> dict:
    return {name: UnixCanBus(bus.channel, bus.bitrate, runtime_dir=runtime_dir, on_wire=False, clock=clock)
            for name, bus in config.buses.items()}


class Rig:
    """The simulated arm and a MotorBus in lock-step: one :meth:`tick` per control period.

    A tick sends its commands stamped at the lock-step time t_k, moves the host's clock to
    t_k + ``REPLY_LEAD`` period (so the replies to them are on the wire, decided as the real-time wire decides
    them), collects them, and moves the lock-step clock on one period: the next tick's frames come after the
    host's clock and wait for it, so a run is deterministic. ``truth()`` is the last truth record (the plant
    at the last encoder sample); ``records`` every record read so far ((K, 27), ``sim.truth.FIELDS``).
    ``start_ns``: the lock-step clock's start (default CLOCK_MONOTONIC now); two rigs started at the same
    instant run bit for bit the same."""

    def __init__(self, config, q0=(0.0, 0.0, 0.0, 0.0), period_s: float | None = None, start_ns: int | None = None,
                 **host_kwargs):
        self.config = config
        self.period_s = float(period_s if period_s is not None else 1.0 / config.control.rate_hz)
        self.runtime_dir = tempfile.mkdtemp(prefix="beltarm-rig-")
        self.host = SimHost(config, interface="unixcan", initial_joint_angles=list(map(float, q0)),
                            runtime_dir=self.runtime_dir, **host_kwargs)
        self.buses = {}
        try:
            self.host.start()
            self.clock = LockStepClock(start_ns)
            self.buses = _nodes(config, self.runtime_dir, self.clock.now_s)
            self.mb = MotorBus(config, self.buses, stamp_offset_s=0.0)   # the nodes stamp in lock-step seconds
            if start_ns is None:                       # after the set-up: stamps near the real clock's
                self.clock.t_ns = time.monotonic_ns()
            self.host.set_clock(self.clock.now_s(), REPLY_TIMEOUT_S)   # from now on only the ticks move it
        except BaseException:
            self.close()
            raise
        self.ticks = 0
        self._records = []

    @property
    def now_s(self) -> float:
        """The lock-step time the next tick's frames are stamped with."""
        return self.clock.now_s()

    def exchange(self, send, deadline_s: float = 0.5, lead: float = REPLY_LEAD, expect=None):
        """``send()`` (frames stamped at the lock-step time), the host's clock ``lead`` periods on, collect,
        the lock-step clock one period on; returns the Measurement."""
        t_k = self.clock.t_ns
        send()
        self.host.set_clock(t_k * 1e-9 + lead * self.period_s, REPLY_TIMEOUT_S)
        state = self.mb.read(time.monotonic() + deadline_s, expect)
        self.clock.t_ns = t_k + int(round(self.period_s * 1e9))
        self.ticks += 1
        return state

    def tick(self, p=ZEROS, v=ZEROS, kp=ZEROS, kd=ZEROS, t=ZEROS, deadline_s=0.5):
        return self.exchange(lambda: self.mb.send_commands(p, v, kp, kd, t), deadline_s)

    def enable(self):
        return self.exchange(self.mb.enable)

    def idle(self, seconds: float) -> None:
        """Let ``seconds`` of lock-step time pass without a frame (the host's clock with it)."""
        self.clock.t_ns += int(round(seconds * 1e9))
        self.host.set_clock(self.clock.now_s(), REPLY_TIMEOUT_S)

    def bus_state(self) -> dict:
        """``MotorBus.health().buses`` judged on the lock-step clock (the replies' stamps), not the real one."""
        from types import SimpleNamespace
        from unittest import mock

        from beltarmd.io.can import motors
        with mock.patch.object(motors, "time", SimpleNamespace(monotonic=lambda: self.now_s)):
            return self.mb.health(1).buses

    def read_truth(self) -> np.ndarray:
        records = self.host.read_truth()
        if len(records):
            self._records.append(records)
        return records

    @property
    def records(self) -> np.ndarray:
        self.read_truth()
        return np.concatenate(self._records) if self._records else np.zeros((0, 27))

    def truth(self) -> dict:
        self.read_truth()
        return self.host.truth()

    @property
    def faults(self):
        return self.host.faults

    def set_faults(self, values: dict) -> dict:
        return self.host.set_faults(values)

    @property
    def counters(self) -> dict:
        return self.host.counters

    def substeps(self) -> float:
        """The plant FMU's RK4 sub-steps of its last integration (read while the lock-step host waits)."""
        plant = self.host.plant
        plant._get_real(plant._component, plant._out_vr, plant._n_out, plant._out)
        return float(plant.substeps[0])

    def close(self):
        mb = getattr(self, "mb", None)
        if mb is not None:
            mb.close()
        for bus in self.buses.values():
            bus.shutdown()
        self.host.stop()
        shutil.rmtree(self.runtime_dir, ignore_errors=True)


def gravity_hold(arm, q):
    """Motor set points and feed-forward torques that hold joint angles ``q`` with motor PD:
    zeta_ff = S^-T g(q), mu_des = S q + K_mu^-1 zeta_ff (the belts stretched by the load)."""
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), np.asarray(q, float))
    zeta_ff = arm.transmission.motor_torques(g)
    return arm.transmission.motor_angles(q) + zeta_ff / arm.K_mu, zeta_ff


class LockStep:
    """The daemon's loop, one tick per call (lock-step, as beltarm cosim runs it), against the simulated arm
    that starts at ``q0`` (default: the config's ``sim.initial_joint_angles_rad``); ``sim`` is its host."""

    def __init__(self, config, q0=None, reply_timeout_s=REPLY_TIMEOUT_S):
        q0 = np.asarray(config.sim.initial_joint_angles_rad if q0 is None else q0, float)
        rate = config.control.rate_hz
        self.runtime_dir = tempfile.mkdtemp(prefix="beltarm-lockstep-")
        clock = LockStepClock(LOCKSTEP_START_NS)
        self.sim = SimHost(config, interface="unixcan", initial_joint_angles=list(map(float, q0)),
                           runtime_dir=self.runtime_dir)
        self.buses = {}
        try:
            self.sim.start()
            self.buses = _nodes(config, self.runtime_dir, clock.now_s)
            self.sim.set_clock(clock.now_s(), REPLY_TIMEOUT_S)
            self.truth = _LockStepHost(self.sim, clock, 1.0 / rate, q0)
            self.controller = Controller(load_arm(config))
            self.supervisor = GoalSupervisor(self.controller)
            self.bus = _LockStepMotorBus(config, self.buses, self.truth, stamp_offset_s=0.0)
            self.loop = ControlLoop(self.supervisor, self.bus, rate, reply_timeout_s=reply_timeout_s,
                                    truth=self.truth, clock=clock)
        except BaseException:
            self.close()
            raise

    def ticks(self, n):
        for _ in range(n):
            self.loop.tick()

    def ask(self, name, args=None, max_ticks=200):
        request = self.loop.request(name, args or {})
        for _ in range(max_ticks):
            self.ticks(1)
            if request.done.is_set():
                return request.reply
        raise AssertionError(f"{name}: no answer in {max_ticks} ticks")

    def close(self):
        bus = getattr(self, "bus", None)
        if bus is not None:
            bus.close()
        for b in self.buses.values():
            b.shutdown()
        self.sim.stop()
        shutil.rmtree(self.runtime_dir, ignore_errors=True)

"""The file-descriptor path (socketcan's): MotorBus and the simulated arm waiting with select().

This kernel has no SocketCAN, so a two-node test bus carries frames over a UNIX datagram socket pair and
exposes its descriptor through ``fileno()`` as python-can's socketcan bus does.
"""
from __future__ import annotations

import socket
import struct
import time

import can
import numpy as np

from beltarmd.io.can.motors import MotorBus
from beltarmd.sim import SimulatedArm
from sim_support import KD, KP, ZEROS, gravity_hold

FRAME = struct.Struct("<dIB?8s")   # timestamp, arbitration id, dlc, error frame, data


class PairBus(can.BusABC):
    """One end of a two-node bus."""

    def __init__(self, sock: socket.socket, name: str):
        super().__init__(channel=name)
        self.sock = sock
        self.channel_info = f"socket pair {name}"

    @classmethod
    def pair(cls, name: str):
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        return cls(a, name), cls(b, name)

    def send(self, msg, timeout=None):
        self.sock.send(FRAME.pack(time.time(), msg.arbitration_id, msg.dlc, msg.is_error_frame,
                                  bytes(msg.data).ljust(8, b"\0")))

    def _recv_internal(self, timeout):
        self.sock.settimeout(timeout)
        try:
            raw = self.sock.recv(FRAME.size)
        except (socket.timeout, BlockingIOError):
            return None, False
        stamp, arbitration_id, dlc, error, data = FRAME.unpack(raw)
        return can.Message(timestamp=stamp, arbitration_id=arbitration_id, is_extended_id=False, dlc=dlc,
                           is_error_frame=error, data=data[:dlc]), False

    def fileno(self):
        return self.sock.fileno()

    def shutdown(self):
        super().shutdown()
        self.sock.close()


def test_hold_over_buses_with_file_descriptors(config, arm):
    pose = np.array([0.5, 0.6, 0.3, 0.2])
    pairs = {name: PairBus.pair(name) for name in config["buses"]}
    mb = MotorBus(config, {name: p[0] for name, p in pairs.items()})
    sim = SimulatedArm(config, initial_joint_angles=pose, buses={name: p[1] for name, p in pairs.items()})
    assert mb._selectable and sim._selectable
    mu_des, zeta_ff = gravity_hold(arm, pose)
    try:
        sim.start()
        mb.enable()
        assert mb.collect(time.monotonic() + 0.5).fresh.all()
        for _ in range(300):
            mb.send_commands(mu_des, ZEROS, KP, KD, zeta_ff)
            assert mb.collect(time.monotonic() + 0.5).fresh.all()
        sim.faults.silent_motors = {1}               # the select() wait ends at the deadline
        mb.send_commands(mu_des, ZEROS, KP, KD, zeta_ff)
        t0 = time.monotonic()
        state = mb.collect(t0 + 0.02)
        assert state.fresh.tolist() == [True, False, True, True] and time.monotonic() - t0 >= 0.02
        end = time.monotonic() + 2.0
        while sim.steps < 301 and time.monotonic() < end:
            time.sleep(0.001)
        assert sim.steps == 301
        assert np.abs(sim.truth()["joint_angle"] - pose).max() < 1e-3
    finally:
        sim.stop()
        mb.close()
        for a, b in pairs.values():
            a.shutdown()
            b.shutdown()

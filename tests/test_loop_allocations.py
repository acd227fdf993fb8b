"""The 1 kHz path keeps no memory per tick: thousands of ticks of the real loop and controller (HOLD and a
ruckig move) against a bus double that itself allocates nothing leave the allocated block count and
tracemalloc's traced memory where they were (a tick's transient Python floats come and go)."""
import sys
import tracemalloc

import numpy as np

from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.daemon.loop import ControlLoop
from beltarmd.daemon.realtime import LockStepClock
from beltarmd.io.hardware import Health, Measurement, MotorHealth


class StillBus:
    """Every motor answers every command with the same preallocated state (the arm at rest at 0)."""

    def __init__(self, n=4):
        self.names = [f"m{i + 1}" for i in range(n)]
        self.state = Measurement.empty(n)
        self.state.fresh[:] = True
        self.state.error_code[:] = 0
        self.state.temperature[:] = 30.0

        self.sent = 0

    def enable(self):
        pass

    def disable(self):
        pass

    def write(self, command):
        pass

    def flush(self):
        self.sent += 1

    def read(self, deadline, expect=None):
        return self.state

    def health(self, hold_ticks):
        return Health(motors=tuple(MotorHealth(name, hold_ticks, None) for name in self.names),
                      buses={"can0": "ok"}, counters={})


def blocks_and_memory(loop, ticks, warm=200):
    """Growth of the allocated blocks and traced bytes over a second window of ``ticks`` ticks (the first
    window takes what a first use allocates once: numpy's and OSQP's caches), and the traced peak."""
    for _ in range(warm):
        loop.tick()
    tracemalloc.start()
    try:
        for _ in range(ticks):
            loop.tick()
        before_blocks = sys.getallocatedblocks()
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(ticks):
            loop.tick()
        after, peak = tracemalloc.get_traced_memory()
        after_blocks = sys.getallocatedblocks()
    finally:
        tracemalloc.stop()
    return after_blocks - before_blocks, after - before, peak - before


def test_hold_and_a_move_keep_no_memory_per_tick(arm):
    published = []
    loop = ControlLoop(GoalSupervisor(Controller(arm)), StillBus(), 1000.0, clock=LockStepClock(),
                       publish=lambda payload: published.__setitem__(slice(None), [payload]))
    loop.request("enable")
    grown_blocks, grown_bytes, peak_bytes = blocks_and_memory(loop, 1500)
    assert loop.controller.mode.name == "HOLD"
    # nothing kept: a leak of one object per tick would be 1500 blocks (100 while moving)
    assert grown_blocks < 50 and grown_bytes < 4096, (grown_blocks, grown_bytes)
    assert peak_bytes < 64 * 1024, peak_bytes            # transient objects (and the once-a-second figures)
    # the bus double's arm stays at 0: a move within the path tolerance (safety.path_tolerance_rad)
    loop.request("goto", {"joint_angle": [0.25, -0.2, 0.2, 0.1]})
    loop.tick()
    assert loop.controller.mode.name == "MOVING"
    grown_blocks, grown_bytes, peak_bytes = blocks_and_memory(loop, 100, warm=20)
    assert loop.controller.mode.name == "MOVING"
    assert grown_blocks < 50 and grown_bytes < 4096, (grown_blocks, grown_bytes)
    assert np.isfinite(loop.command.motor_torque_cmd).all() and len(published) == 1

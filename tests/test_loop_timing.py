"""The loop's timing policy on the lock-step clock: the commands go out at the send phase, the controller's
clock counts missed periods too, and the belt observer predicts across missed ticks."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.daemon.loop import ControlLoop
from beltarmd.daemon.realtime import LockStepClock
from beltarmd.description.config import load_config
from beltarmd.errors import ConfigError
from daemon_fakes import RigidArmBus

PERIOD_NS = 1_000_000


class StampingBus(RigidArmBus):
    """The rigid-arm double that notes the clock at each flush."""

    def __init__(self, arm, clock):
        super().__init__(arm)
        self.clock, self.sent_ns = clock, []

    def flush(self):
        self.sent_ns.append(self.clock.now_ns())
        super().flush()


class LateClock(LockStepClock):
    """A lock-step clock whose send-phase waits run ``late_ns`` long in the ticks of ``late_ticks`` (the
    compute of those ticks took that much longer)."""

    def __init__(self, late_ticks=(), late_ns=0):
        super().__init__(10 ** 12)
        self.late_ticks, self.late_ns, self.phase_waits = set(late_ticks), late_ns, 0

    def wait_until(self, deadline_ns):
        if deadline_ns % PERIOD_NS:                  # the send phase (a deadline is a whole period)
            if self.phase_waits in self.late_ticks:
                deadline_ns += self.late_ns
            self.phase_waits += 1
        return super().wait_until(deadline_ns)


def _loop(arm, clock, phase_us):
    bus = StampingBus(arm, clock)
    loop = ControlLoop(GoalSupervisor(Controller(arm)), bus, 1000.0, clock=clock, send_phase_us=phase_us)
    return loop, bus


def test_commands_go_out_at_the_send_phase_after_each_deadline(arm):
    clock = LateClock()
    loop, bus = _loop(arm, clock, 300.0)
    stamps = []
    for _ in range(20):
        loop.tick()
        stamps.append(int(loop.timing.stamp_ns[0]))
    # tick 0 sends once before its collect (nothing answered yet), then every tick at deadline + 300 us
    np.testing.assert_array_equal(np.array(bus.sent_ns[1:]) - np.array(stamps), 300_000)
    loop0, bus0 = _loop(arm, LateClock(), 0.0)
    for _ in range(5):
        loop0.tick()
    assert bus0.sent_ns[1] == int(loop0.timing.stamp_ns[0]) - 4 * PERIOD_NS    # 0: at once, at the deadline


def test_a_missed_deadline_moves_the_controllers_clock_on_with_the_arm(arm):
    clock = LateClock(late_ticks={10}, late_ns=1_500_000)   # tick 10 sends 1.8 ms after its deadline
    loop, bus = _loop(arm, clock, 300.0)
    times, stamps = [], []
    for _ in range(20):
        loop.tick()
        times.append(float(loop.timing.time_s[0]))
        stamps.append(int(loop.timing.stamp_ns[0]))
    assert loop.stats.overruns == 1
    steps = np.diff(stamps)
    assert sorted(set(steps.tolist())) == [PERIOD_NS, 2 * PERIOD_NS]      # one deadline skipped
    np.testing.assert_allclose(np.diff(times), steps * 1e-9, rtol=0, atol=1e-12)   # the clock with them


def test_a_send_phase_over_half_the_period_is_refused(write_config):
    with pytest.raises(ConfigError, match="control.send_phase_us: expected at most half the period"):
        load_config(write_config(lambda d: d["control"].update(send_phase_us=600.0)))
    with pytest.raises(ConfigError, match="send_phase_us"):
        load_config(write_config(lambda d: d["control"].update(rate_hz=2000.0, send_phase_us=300.0)))
    assert load_config(write_config(lambda d: d["control"].update(rate_hz=100.0, send_phase_us=300.0)))


def test_a_period_the_motors_can_timeout_cannot_cover_twice_is_refused(write_config):
    """At 50 Hz one missed deadline leaves the motors 40 ms without a command, past their 25 ms CAN timeout:
    refused, naming the rate and the timeout; a motor type flashed with a longer one (a partial override of
    the built-in type: only can_timeout_s given) or none (0) passes."""
    with pytest.raises(ConfigError, match=r"control.rate_hz: .*motor m1's CAN timeout "
                                          r"\(motor_types.beltarm-6nm.can_timeout_s = 0.025 s\).*40 ms"):
        load_config(write_config(lambda d: d["control"].update(rate_hz=50.0)))
    for timeout_s in (0.25, 0.0):
        cfg = load_config(write_config(lambda d: (d["control"].update(rate_hz=50.0),
                                                  d.update(motor_types={"beltarm-6nm": {"can_timeout_s": timeout_s}}))))
        motor_type = cfg.motor_types["beltarm-6nm"]
        assert motor_type.can_timeout_s == timeout_s and motor_type.V_MAX == 200.0 and motor_type.firmware == "bgkatz-7"


def test_the_belt_observer_predicts_across_missed_deadlines(config, monkeypatch):
    """The paper trajectory in lock-step, once as is and once with a missed deadline every 200 ticks:
    tracking stays within a small factor (the observer restarting from the raw estimate at each gap lost
    the payload and belt estimates: 13x the rms)."""
    from beltarmd.daemon import realtime
    from beltarmd.plant.cosim import cosimulate
    from beltarmd.planning.library import TrajectoryLibrary
    trajectory = TrajectoryLibrary(config=config).load_local("paper_actuation")
    plain = cosimulate(config, trajectory, feedback="belt_lqr", start_at_trajectory=False).report

    waits = {"n": 0}
    wait_until = realtime.LockStepClock.wait_until

    def late_every_200(self, deadline_ns):
        if deadline_ns % PERIOD_NS:
            waits["n"] += 1
            if waits["n"] % 200 == 0:
                deadline_ns += 900_000                 # sent 1.2 ms after the deadline: the next one missed
        return wait_until(self, deadline_ns)
    monkeypatch.setattr(realtime.LockStepClock, "wait_until", late_every_200)
    late = cosimulate(config, trajectory, feedback="belt_lqr", start_at_trajectory=False)
    assert late.report and late.goal_state == "done", late.goal_reason
    assert late.report["rms_error_rad"] < 3.0 * plain["rms_error_rad"], (late.report, plain)

"""FaultMonitor.check(record, measurement, now): each reason, and silence while the motors are off or a fault is latched."""
import time

import numpy as np
import pytest

from beltarmd.control.operating_modes import Mode
from beltarmd.control.record import FLAG_MOTORS_ON, FLAG_REPLY_MISSING, Command, MotorState, Timing
from beltarmd.daemon.faults import FaultMonitor
from beltarmd.io.hardware import Health, Measurement, MotorHealth


class Bus:
    """The hardware's health as the fault monitor words its reasons; ``measurement.bus_off`` per motor."""

    names = ["m1", "m2", "m3", "m4"]

    def __init__(self):
        self.state = {"can0": "ok", "can1": "ok"}
        self.measurement = Measurement.empty(4)

    def health(self, hold_ticks):
        return Health(motors=tuple(MotorHealth(n, 0, "no reply") for n in self.names), buses=dict(self.state),
                      counters={})


@pytest.fixture
def monitor(config):
    return FaultMonitor(config.safety, 1000.0, Bus())


class Records:
    """What the monitor reads: the loop's motor state (its flags too), the law's last command (mode), the
    loop's timing (overrun streak)."""

    def __init__(self):
        self.motors, self.command, self.timing = MotorState(), Command(), Timing()
        self.mode, self.overrun_streak = self.command.mode, self.timing.overrun_streak
        for name in ("flags", "motor_fresh", "motor_error", "motor_temperature"):
            setattr(self, name, getattr(self.motors, name))


def on_record():
    rec = Records()
    rec.motor_fresh[:] = 1
    rec.mode[0] = Mode.HOLD
    rec.flags[0] = FLAG_MOTORS_ON
    rec.motor_error[:] = 0
    rec.motor_temperature[:] = 30.0
    return rec


def check(monitor, rec, now_s):
    """As the loop calls it: FLAG_REPLY_MISSING set where a motor's reply is missing."""
    rec.flags[0] = (int(rec.flags[0]) & ~FLAG_REPLY_MISSING) | (0 if rec.motor_fresh.all() else FLAG_REPLY_MISSING)
    return monitor.check(rec.motors, rec.command, rec.timing, monitor.hardware.measurement, now_s)


def run(monitor, rec, ticks, t0=None):
    """``ticks`` ticks of 1 ms from ``t0`` (default: now, CLOCK_MONOTONIC s, as the loop's deadlines)."""
    t0 = time.monotonic() if t0 is None else t0
    reasons = [check(monitor, rec, t0 + k * 1e-3) for k in range(ticks)]
    return [(k, r) for k, r in enumerate(reasons) if r is not None]


def test_all_well_no_reason(monitor):
    assert run(monitor, on_record(), 3000) == []


def test_a_silent_motor_after_the_ticks_and_the_time(config, monitor):
    rec = on_record()
    t0 = time.monotonic()
    assert run(monitor, rec, 1, t0) == []              # its last reply: at t0
    rec.motor_fresh[2] = 0
    found = run(monitor, rec, 50, t0 + 1e-3)
    limit = config.safety.missing_reply_ticks
    spans = int(np.ceil(config.safety.missing_reply_time_s / 1e-3))
    k, reason = found[0]
    # silent for `limit` ticks spanning `spans` ms since its last reply (the float sum may round up a tick)
    assert k + 1 in (max(limit, spans), max(limit, spans) + 1) and reason.startswith("motor m3: no reply for")
    np.testing.assert_array_equal(monitor.misses, [0, 0, 50, 0])


def test_a_stall_of_the_process_is_not_a_silent_motor(config, monitor):
    rec = on_record()
    rec.motor_fresh[1] = 0          # missing ticks enough, but all within a fraction of the time
    assert [r for r in (check(monitor, rec, time.monotonic() + 1e-6 * k) for k in range(30)) if r] == []


def test_lossy_motor_faults_at_the_end_of_the_window(config, monitor):
    rec = on_record()
    window = int(config.safety.reply_loss_window_s * 1000)
    reasons, t0 = [], time.monotonic()
    for k in range(window):
        rec.motor_fresh[3] = 0 if k % 2 else 1      # half lost, never silent long
        reasons.append(check(monitor, rec, t0 + k * 1e-3))
    assert reasons[-1] is not None and "motor m4: 50.0% of its replies lost" in reasons[-1]
    assert all(r is None for r in reasons[:-1])


def test_error_code_temperature_overrun_streak(config, monitor):
    rec = on_record()
    rec.motor_error[1] = 7
    assert check(monitor, rec, 0.0) == "motor m2 reports error code 7"
    rec.motor_error[1] = 0
    rec.motor_temperature[3] = config.safety.max_motor_temperature_C + 5
    assert check(monitor, rec, 0.001).startswith("motor m4 at ")
    rec.motor_temperature[3] = np.nan                 # unknown is no fault
    rec.overrun_streak[0] = config.safety.overrun_streak_limit
    assert "deadlines missed in a row" in check(monitor, rec, 0.002)


def test_bus_off_names_the_bus(monitor):
    rec = on_record()
    rec.motor_fresh[:2] = 0
    monitor.hardware.measurement.bus_off[:2] = True     # m1, m2: their bus is off
    monitor.hardware.state["can0"] = "bus-off"
    assert check(monitor, rec, 0.0) == "bus can0: bus-off"


def test_a_bus_off_again_after_it_answered_is_named_again(monitor):
    rec, hw = on_record(), monitor.hardware
    rec.motor_fresh[:2] = 0
    hw.measurement.bus_off[:2] = True
    hw.state["can0"] = "bus-off"
    assert check(monitor, rec, 0.0) == "bus can0: bus-off"
    assert check(monitor, rec, 0.001) is None           # still off: said once
    rec.motor_fresh[:] = 1                               # back: every motor answered
    hw.measurement.bus_off[:] = False
    hw.state["can0"] = "ok"
    assert check(monitor, rec, 0.002) is None
    rec.motor_fresh[:2] = 0                              # off again
    hw.measurement.bus_off[:2] = True
    hw.state["can0"] = "bus-off"
    assert check(monitor, rec, 0.003) == "bus can0: bus-off"


def test_nothing_judged_with_motors_off_or_in_fault(monitor):
    rec = on_record()
    rec.motor_fresh[:] = 0
    rec.motor_error[:] = 3
    rec.flags[0] = 0                                  # motors off
    assert run(monitor, rec, 100) == []
    rec.flags[0] |= FLAG_MOTORS_ON
    rec.mode[0] = Mode.FAULT
    assert run(monitor, rec, 100, time.monotonic() + 0.1) == []
    assert monitor.misses.min() == 200                # still counted (the loop stops waiting for them)

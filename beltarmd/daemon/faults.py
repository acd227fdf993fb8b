"""The loop's fault detection: :meth:`FaultMonitor.check` judges one tick, returns why to fault or None.

What it judges (``safety`` section), with the motors on and no fault latched:

- a motor silent for ``missing_reply_ticks`` ticks spanning ``missing_reply_time_s`` (both: a stall of the
  whole process, one long tick, is not a motor gone silent);
- more than ``max_reply_loss_fraction`` of a motor's replies lost in a window of ``reply_loss_window_s``
  (stale data, even flagged, must not become the normal case);
- a bus gone bus-off (the measurement's ``bus_off``: an error frame said so, or a send found the interface
  down);
- a motor reporting an error code, or hotter than ``max_motor_temperature_C``;
- ``overrun_streak_limit`` deadlines missed in a row.

It also counts each motor's ticks since its last valid reply (``misses``), which the loop uses to
extrapolate a missing motor angle and, in FAULT, to stop waiting for motors gone silent. Nothing is
allocated per tick unless a fault is found (its reason string).
"""
from __future__ import annotations

import time

import numpy as np

from ..control.operating_modes import Mode
from ..control.record import FLAG_MOTORS_ON, FLAG_REPLY_MISSING, Command, MotorState, Timing
from ..io.hardware import Measurement

FAULT = int(Mode.FAULT)


class FaultMonitor:
    """``FaultMonitor(safety, rate_hz, hardware)``: the :class:`~beltarmd.io.hardware.Hardware` gives the motor
    names, and its ``health`` the words of a reason once a fault is found."""

    def __init__(self, safety: dict, rate_hz: float, hardware):
        self.hardware = hardware
        self.names = list(hardware.names)
        n = len(self.names)
        self.miss_ticks_limit = safety.missing_reply_ticks
        self.miss_time_limit_s = safety.missing_reply_time_s
        self.max_temperature_C = safety.max_motor_temperature_C
        self.overrun_limit = safety.overrun_streak_limit
        self.loss_limit = safety.max_reply_loss_fraction
        self.loss_window = max(1, int(round(safety.reply_loss_window_s * rate_hz)))
        self.misses = np.zeros(n, dtype=np.int64)       # ticks since each motor's last valid reply
        self.last_fresh_s = np.full(n, time.monotonic())   # a motor silent from the start: since now
        self._fresh = np.zeros(n, dtype=bool)
        self._window_ticks = 0
        self._window_missed = np.zeros(n, dtype=np.int64)
        self._bus_off_seen = False                      # a bus was off when last judged
        self._counting = False                          # a motor missed a reply since all last replied

    def check(self, motors: MotorState, command: Command, timing: Timing, measurement: Measurement,
              now_s: float) -> str | None:
        """This tick's verdict from the loop's ``motors`` (motor_fresh, motor_error, motor_temperature, its
        flags), the mode the law last commanded (``command``, the previous tick's), ``timing``'s
        overrun_streak and the hardware's ``measurement`` (bus_off) at ``now_s`` (s, the tick's deadline):
        the reason to fault, or None."""
        flags = int(motors.flags[0])
        misses = self.misses
        missing = bool(flags & FLAG_REPLY_MISSING)
        if missing:
            fresh = self._fresh
            np.not_equal(motors.motor_fresh, 0, out=fresh)
            np.add(misses, 1, out=misses)
            np.copyto(misses, 0, where=fresh)
            np.copyto(self.last_fresh_s, now_s, where=fresh)
            self._counting = True
        else:                                           # the common case: everyone replied
            if self._counting:
                misses.fill(0)
                self._counting = False
                self._bus_off_seen = False              # every bus answered: none is off any more
            self.last_fresh_s.fill(now_s)
        if command.mode[0] == FAULT or not flags & FLAG_MOTORS_ON:
            if self._window_ticks:
                self._window_ticks = 0
                self._window_missed[:] = 0
            return None
        self._window_ticks += 1
        if missing:
            np.add(self._window_missed, 1, out=self._window_missed)
            np.subtract(self._window_missed, fresh, out=self._window_missed)
            off = bool(measurement.bus_off.any())
            if off != self._bus_off_seen:          # an error frame said bus-off (or a send found it down)
                self._bus_off_seen = off
                down = [name for name, st in self.hardware.health(1).buses.items() if st == "bus-off"]
                if down:
                    return f"bus {', '.join(down)}: bus-off"
            worst = int(misses.argmax())
            silent_s = now_s - self.last_fresh_s[worst]
            if misses[worst] >= self.miss_ticks_limit and silent_s >= self.miss_time_limit_s:
                return (f"motor {self.names[worst]}: {self.hardware.health(1).motors[worst].silence} for {int(misses[worst])} ticks "
                        f"({silent_s * 1e3:.1f} ms; safety.missing_reply_ticks/_time_s)")
        if self._window_ticks >= self.loss_window:
            worst = int(self._window_missed.argmax())
            lost = self._window_missed[worst] / self._window_ticks
            self._window_ticks = 0
            self._window_missed[:] = 0
            if lost > self.loss_limit:
                return (f"motor {self.names[worst]}: {lost:.1%} of its replies lost in the last "
                        f"{self.loss_window} ticks (safety.max_reply_loss_fraction = {self.loss_limit})")
        error = motors.motor_error
        if error.any() and error.max() > 0:
            i = int(error.argmax())
            return f"motor {self.names[i]} reports error code {int(error[i])}"
        temperature = motors.motor_temperature
        if temperature.max() > self.max_temperature_C:      # nan compares False
            i = int(np.nanargmax(temperature))
            return (f"motor {self.names[i]} at {temperature[i]:.0f} C "
                    f"(safety.max_motor_temperature_C = {self.max_temperature_C})")
        streak = int(timing.overrun_streak[0])
        if streak >= self.overrun_limit:
            return f"{streak} deadlines missed in a row (safety.overrun_streak_limit)"
        return None

"""The arm's hardware as the control loop sees it: one interface, whatever is behind it.

As ros2_control's hardware ``read``/``write`` and libfranka's ``state = robot.update(command)``: per tick the
loop reads one :class:`Measurement` and writes one command, and asks for the hardware's :class:`Health`
only when it decides something about trust (an enable, a fault's reason, ``status``). :class:`Hardware`
is that interface; :class:`~beltarmd.io.can.motors.MotorBus` implements it for the motors on CAN (the
real arm on SocketCAN, the simulated arm on ``unixcan``: the simulator is hardware behind the same buses),
the tests' doubles implement it without CAN.

Single writer: the hardware alone writes its :class:`Measurement` (preallocated, refilled in place by
each ``read``); the loop's state-in corrects it into the loop's own ``MotorState``
(``beltarmd.control.record``). The command is the law's ``Command``'s MIT block, which the law alone writes.
:class:`Measurement` is a slotted class of preallocated arrays, not a structured buffer like the records
the loop and the law write: it never goes on the wire, and the buses fill its arrays in their own types
(bools, error codes) with ``out=`` and masks, field by field.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(slots=True)
class Measurement:
    """One tick's replies, per motor (preallocated; ``Hardware.read`` refills it in place and returns it)."""

    position: np.ndarray     # rad, motor side: mu (the encoders' own frame where no calibration is applied)
    velocity: np.ndarray     # rad/s
    torque: np.ndarray       # Nm, as the motor reports it
    fresh: np.ndarray        # bool: a valid reply arrived this tick (else the values are the last valid ones)
    stamp: np.ndarray        # s, time.monotonic() when the reply was received (nan: never)
    temperature: np.ndarray  # deg C (nan: unknown, e.g. 6-byte replies)
    error_code: np.ndarray   # int: the motor's error code (0 ok, -1 unknown)
    voltage: np.ndarray      # V, byte 6 of a 7-byte reply (nan: unknown)
    bus_off: np.ndarray      # bool: the motor's bus is off (an error frame said so, or a send found it down)

    @classmethod
    def empty(cls, n: int) -> "Measurement":
        return cls(position=np.zeros(n), velocity=np.zeros(n), torque=np.zeros(n),
                   fresh=np.zeros(n, dtype=bool), stamp=np.full(n, np.nan), temperature=np.full(n, np.nan),
                   error_code=np.full(n, -1, dtype=np.int64), voltage=np.full(n, np.nan),
                   bus_off=np.zeros(n, dtype=bool))


@dataclass(frozen=True)
class MotorHealth:
    """One motor's trust, judged against ``hold_ticks`` (``safety.enable_valid_reply_ticks``)."""

    name: str
    valid_ticks: int             # valid replies since it was last silent or one of its replies was rejected
    reason: str | None           # why it is not trusted (None: trusted): "no reply (...)", "replies <why>", ...
    warming: bool = False        # it answers validly, not for long enough yet
    silence: str = "no reply"    # what its missing valid replies are: "no reply", or "replies <why rejected>"
    voltage_V: float | None = None
    temperature_C: float | None = None

    @property
    def trusted(self) -> bool:
        return self.reason is None

    def as_dict(self) -> dict:
        """For ``status``'s ``motor_replies``."""
        return {"name": self.name, "trusted": self.trusted, "reason": self.reason, "voltage_V": self.voltage_V,
                "temperature_C": self.temperature_C}


@dataclass(frozen=True)
class Health:
    """The hardware's own account, built on request (never per tick)."""

    motors: tuple[MotorHealth, ...]
    buses: dict                  # bus name -> "ok" | "bus-off" | "silent"
    counters: dict               # what it counted since it was opened (``missing``: per motor, ...)

    def untrusted(self) -> list[tuple[int, MotorHealth]]:
        return [(i, m) for i, m in enumerate(self.motors) if not m.trusted]


class Hardware(Protocol):
    """What the control loop needs of the arm's hardware."""

    names: list[str]             # the motors, in the config's order (the rows of every array)

    def read(self, deadline_s: float, expect=None) -> Measurement:
        """This tick's replies: those there, and the awaited ones until ``deadline_s`` (time.monotonic());
        ``expect`` (bool per motor): await only these."""

    def write(self, command: np.ndarray) -> None:
        """The MIT command ((5, n): p_des, v_des, kp, kd, t_ff rows, motor space) encoded for :meth:`flush`."""

    def flush(self) -> None:
        """What :meth:`write` encoded onto the wire (the loop writes as soon as the law is done and flushes
        at its send phase)."""

    def enable(self) -> None:
        """Every motor into motor mode (each answers)."""

    def disable(self) -> None:
        """Every motor out of motor mode: no torque."""

    def health(self, hold_ticks: int) -> Health:
        """Trust per motor against ``hold_ticks``, the buses' states, the counters."""


__all__ = ["Hardware", "Health", "Measurement", "MotorHealth"]

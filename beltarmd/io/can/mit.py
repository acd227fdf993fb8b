"""The MIT "mini cheetah" CAN protocol of T-Motor AK / CubeMars actuators and the arm's own motors.

Command frame (8 bytes, CAN id = the motor's id), big-endian bit fields, each value mapped linearly
from its type's ``[min, max]`` onto the unsigned integers of its width::

    position p_des 16 bit | velocity v_des 12 | kp 12 | kd 12 | feed-forward torque t_ff 12
    b0 b1 = p            b2 b3hi = v          b3lo b4 = kp  b5 b6hi = kd  b6lo b7 = t

Reply frame (to the master id, ``can.reply_can_id``, 0 by default)::

    b0 = motor id | b1 b2 = position 16 | b3 b4hi = velocity 12 | b4lo b5 = torque 12
    [7-byte variant (bgkatz-7): b6 = voltage, 0..255 -> 0..40 V]
    [8-byte variant (cubemars-8): b6 = temperature + 40 (deg C, 0..255 -> -40..215) | b7 = error code]

Which variant a motor sends is its type's ``firmware`` (``beltarmd.description.firmware``).

Special frames: ``FF FF FF FF FF FF FF FC`` enter motor mode, ``... FD`` exit motor mode,
``... FE`` set the current position as zero.

Quantisation: ``u = round((x - min) (2^bits - 1) / (max - min))`` and back ``x = min + u (max - min) /
(2^bits - 1)``, so a round trip errs by at most half a quantum ``(max - min) / (2^bits - 1) / 2``. The
motors' firmware truncates instead (one quantum at most); the simulated motors do as the firmware. Zero is
no code point (the codes split the range into an odd number of steps): a motor at rest reads half a
quantum off. Values
outside ``[min, max]`` are saturated to the rim and *counted* (the encoders return how many fields
saturated), never wrapped; non-finite values raise ``ValueError``. In a reply, a field at either rim means
the motor's value was saturated (its true value is unknown): :func:`reply_at_rim` tells.

The ranges of a motor type come from ``cfg.motor_types`` (built-ins in
``beltarmd.description.config.BUILTIN_MOTOR_TYPES``). The codec is plain Python on preallocated
``bytearray`` buffers: nothing on the 1 kHz path allocates beyond Python floats.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ...description.firmware import VOLTAGE_MAX_V

P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12
P_MAX_INT = (1 << P_BITS) - 1      # 65535
U12_MAX = (1 << 12) - 1            # 4095

SPECIAL_PREFIX = b"\xff" * 7
ENTER_MOTOR_MODE = SPECIAL_PREFIX + b"\xfc"
EXIT_MOTOR_MODE = SPECIAL_PREFIX + b"\xfd"
SET_ZERO = SPECIAL_PREFIX + b"\xfe"
SPECIAL_FRAMES = {"enter": ENTER_MOTOR_MODE, "exit": EXIT_MOTOR_MODE, "zero": SET_ZERO}
_SPECIAL_BY_LAST = {0xFC: "enter", 0xFD: "exit", 0xFE: "zero"}

TEMPERATURE_OFFSET_C = 40          # reply byte 6 = temperature + 40 (8-byte variant)
VOLTAGE_SCALE_V = VOLTAGE_MAX_V / 255.0   # reply byte 6 = voltage (7-byte variant)
# Error codes of the 8-byte reply (CubeMars numbering); 0 = no fault.
ERROR_CODES = {0: "ok", 1: "over-temperature", 2: "over-current", 3: "over-voltage", 4: "under-voltage",
               5: "encoder fault", 6: "phase current unbalance"}


@dataclass(frozen=True)
class MitRanges:
    """The ``[min, max]`` of each protocol field of one motor type (rad, rad/s, Nm/rad, Nms/rad, Nm)."""

    p_range: tuple[float, float]
    v_range: tuple[float, float]
    kp_range: tuple[float, float]
    kd_range: tuple[float, float]
    t_range: tuple[float, float]

    @classmethod
    def from_config(cls, motor_type) -> "MitRanges":
        """From a :class:`~beltarmd.description.sections.MotorTypeConfig`."""
        return cls(**{k: (float(getattr(motor_type, k)[0]), float(getattr(motor_type, k)[1])) for k in
                      ("p_range", "v_range", "kp_range", "kd_range", "t_range")})


class _Field:
    """One linearly mapped field: float <-> unsigned integer of ``bits`` bits."""

    __slots__ = ("name", "lo", "hi", "max_int", "to_int", "to_float")

    def __init__(self, name: str, value_range: tuple[float, float], bits: int):
        self.name = name
        self.lo, self.hi = value_range
        self.max_int = (1 << bits) - 1
        self.to_int = self.max_int / (self.hi - self.lo)
        self.to_float = (self.hi - self.lo) / self.max_int

    @property
    def quantum(self) -> float:
        return self.to_float

    def encode(self, x: float, truncate: bool = False) -> tuple[int, bool]:
        """(integer, saturated): rounded, or truncated as the motors' firmware does. Raises ValueError on
        NaN or infinity."""
        if not math.isfinite(x):
            raise ValueError(f"{self.name}: expected a finite number, got {x}")
        if x <= self.lo:
            return 0, x < self.lo
        if x >= self.hi:
            return self.max_int, x > self.hi
        u = (x - self.lo) * self.to_int
        return (int(u) if truncate else round(u)), False

    def decode(self, u: int) -> float:
        return self.lo + u * self.to_float


class MitCodec:
    """Encoder/decoder for one motor type's ranges.

    ``encode_command(out, p, v, kp, kd, t) -> saturated`` writes 8 bytes into ``out`` (a bytearray, e.g. a
    preallocated ``can.Message.data``) and returns how many of the five fields were saturated.
    """

    def __init__(self, ranges: MitRanges):
        self.ranges = ranges
        self.p = _Field("position", ranges.p_range, P_BITS)
        self.v = _Field("velocity", ranges.v_range, V_BITS)
        self.kp = _Field("kp", ranges.kp_range, KP_BITS)
        self.kd = _Field("kd", ranges.kd_range, KD_BITS)
        self.t = _Field("torque", ranges.t_range, T_BITS)
        # the fastest a motor of this type can report moving (rad/s): bounds plausible position jumps
        self.max_speed = max(abs(ranges.v_range[0]), abs(ranges.v_range[1]))

    @classmethod
    def from_config(cls, motor_type) -> "MitCodec":
        return cls(MitRanges.from_config(motor_type))

    def quanta(self) -> dict[str, float]:
        """One quantum of each field (rad, rad/s, Nm/rad, Nms/rad, Nm)."""
        return {f.name: f.quantum for f in (self.p, self.v, self.kp, self.kd, self.t)}

    # ------------------------------------------------------------------ commands (master -> motor)
    def encode_command(self, out: bytearray, p: float, v: float, kp: float, kd: float, t: float) -> int:
        p_i, s0 = self.p.encode(p)
        v_i, s1 = self.v.encode(v)
        kp_i, s2 = self.kp.encode(kp)
        kd_i, s3 = self.kd.encode(kd)
        t_i, s4 = self.t.encode(t)
        if (p_i == P_MAX_INT and v_i == U12_MAX and kp_i == U12_MAX and kd_i == U12_MAX
                and 0xFFC <= t_i <= 0xFFE):
            kd_i -= 1  # the frame would read as a special frame (FF..FC/FD/FE): one kd quantum less
        out[0] = p_i >> 8
        out[1] = p_i & 0xFF
        out[2] = v_i >> 4
        out[3] = ((v_i & 0xF) << 4) | (kp_i >> 8)
        out[4] = kp_i & 0xFF
        out[5] = kd_i >> 4
        out[6] = ((kd_i & 0xF) << 4) | (t_i >> 8)
        out[7] = t_i & 0xFF
        return s0 + s1 + s2 + s3 + s4

    def decode_command(self, data) -> tuple[float, float, float, float, float]:
        """(p, v, kp, kd, t) from an 8-byte command (the motor's side; the simulator uses it)."""
        p_i = (data[0] << 8) | data[1]
        v_i = (data[2] << 4) | (data[3] >> 4)
        kp_i = ((data[3] & 0xF) << 8) | data[4]
        kd_i = (data[5] << 4) | (data[6] >> 4)
        t_i = ((data[6] & 0xF) << 8) | data[7]
        return (self.p.decode(p_i), self.v.decode(v_i), self.kp.decode(kp_i), self.kd.decode(kd_i),
                self.t.decode(t_i))

    # ------------------------------------------------------------------ replies (motor -> master)
    def encode_reply(self, out: bytearray, motor_id: int, p: float, v: float, t: float,
                     temperature_C: float = 25.0, error_code: int = 0, truncate: bool = False,
                     reply_bytes: int = 8, voltage_V: float = 24.0) -> int:
        """Write a reply of ``reply_bytes`` (6, 7 or 8) into ``out`` (at least that long); returns how many
        of p, v, t were saturated. Saturates like the master side (tests use it; the simulated firmware
        packs its replies as the firmware does, wrapping: ``beltarmd.sim.firmware``).

        ``truncate``: quantise as the motors' firmware does (``(int)`` in its float_to_uint: an error of
        up to one quantum, e.g. 0 rad/s reads -0.049 rad/s on +-200 rad/s)."""
        p_i, s0 = self.p.encode(p, truncate)
        v_i, s1 = self.v.encode(v, truncate)
        t_i, s2 = self.t.encode(t, truncate)
        out[0] = motor_id & 0xFF
        out[1] = p_i >> 8
        out[2] = p_i & 0xFF
        out[3] = v_i >> 4
        out[4] = ((v_i & 0xF) << 4) | (t_i >> 8)
        out[5] = t_i & 0xFF
        if reply_bytes == 7:
            out[6] = min(255, max(0, int(voltage_V / VOLTAGE_SCALE_V)))
        elif reply_bytes == 8:
            out[6] = min(255, max(0, int(round(temperature_C)) + TEMPERATURE_OFFSET_C))
            out[7] = error_code & 0xFF
        return s0 + s1 + s2

    def decode_reply(self, data) -> tuple[int, float, float, float]:
        """(motor id, position rad, velocity rad/s, torque Nm) of a 6-, 7- or 8-byte reply."""
        p_i, v_i, t_i = reply_ints(data)
        return data[0], self.p.decode(p_i), self.v.decode(v_i), self.t.decode(t_i)


def reply_ints(data) -> tuple[int, int, int]:
    """The raw (position, velocity, torque) integers of a reply."""
    return ((data[1] << 8) | data[2], (data[3] << 4) | (data[4] >> 4), ((data[4] & 0xF) << 8) | data[5])


def reply_at_rim(p_i: int, v_i: int, t_i: int) -> bool:
    """True when a reply field sits at its range's rim: the motor saturated it, the true value is unknown."""
    return p_i == 0 or p_i == P_MAX_INT or v_i == 0 or v_i == U12_MAX or t_i == 0 or t_i == U12_MAX


def reply_temperature_C(data) -> float:
    """deg C of an 8-byte reply (nan for the other variants)."""
    return float(data[6] - TEMPERATURE_OFFSET_C) if len(data) >= 8 else math.nan


def reply_error_code(data) -> int:
    """The error code of an 8-byte reply (-1 for the other variants)."""
    return data[7] if len(data) >= 8 else -1


def reply_voltage_V(data) -> float:
    """V of a 7-byte reply (0..40 V in 255 steps; nan for the other variants)."""
    return data[6] * VOLTAGE_SCALE_V if len(data) == 7 else math.nan


def special_kind(data) -> str | None:
    """'enter', 'exit' or 'zero' for a special frame, else None (a regular command)."""
    if len(data) == 8 and data[:7] == SPECIAL_PREFIX:
        return _SPECIAL_BY_LAST.get(data[7])
    return None


def codecs_for(config) -> list[MitCodec]:
    """One codec per motor, in config order, from its type's ranges."""
    types = config.motor_types
    return [MitCodec.from_config(types[m.type]) for m in config.motors]

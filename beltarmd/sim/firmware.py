"""One simulated motor's firmware, as bgkatz/motorcontrol's code does it (``Core/Src/can.c``, ``math_ops.c``,
``fsm.c``, ``position_sensor.c``, ``stm32f4xx_it.c``), for the MIT mode the CubeMars/T-motor AK motors follow.

* **Commands** are unpacked with ``uint_to_float`` on the type's flash ranges (``MitCodec.decode_command``);
  every frame is answered, special frames (enter/exit motor mode, set zero) included.
* **Replies** are packed with ``float_to_uint``, which truncates (``(int)``, towards zero) and does NOT clamp:
  a position beyond +-P_MAX wraps modulo 2^16, a velocity or torque modulo 2^12, and a torque beyond its range
  spills into the velocity's low bits (byte 4 is ``((v & 0xF) << 4) + (t >> 8)``). Only a value within a
  quantum of a rim lands on a rim code. :func:`pack_reply` is that code.
* **Variants**: 6 bytes (bgkatz-6), 7 (bgkatz-7: byte 6 voltage 0..40 V; the torque field the *peak* q current
  since the last command, when ``sim.peak_current_torque``), 8 (cubemars-8: temperature + 40, error code).
* **CAN timeout**: ``can_timeout_s`` of the type (CAN_TIMEOUT cycles / 40 kHz; 0 = none) of plant time
  without a regular command zeros p_des, v_des, kp, kd and t_ff (``zero_commands``): the motor goes limp
  until the next command.
* **Encoder**: the position is the encoder's single-turn angle (the rotor's, less the flash's M_ZERO) made
  multi-turn from power-up, divided by GR. At power-up the firmware starts the turn count at 0, or -1 when
  the single-turn angle is above pi/2 (``position_sensor.c``): the first reading lies in (-3 pi/2, pi/2].
  With ``sim.encoder_offset_seed`` set, each motor's single-turn zero is an unknown offset drawn from that
  seed (as on an arm whose encoders were never calibrated: ``beltarmd calibrate`` finds them); with it null
  (the default) the encoders read the plant's motor angle (zero offsets, the default simulated arm needs
  no calibration).
* **Wiring**: ``wiring`` -1 (``sim.flipped_motors``) is a motor mounted or wired the other way round: its
  encoder reads and its torque turns against the plant's motor angle (a wiring error for ``beltarmd
  calibrate``'s direction check to find; ``motors[].direction: -1`` is the configuration's answer to it).
"""
from __future__ import annotations

import math
import random

from ..description.firmware import FIRMWARE_VARIANTS, FIRMWARE_LOOP_HZ, VOLTAGE_MAX_V
from ..io.can.mit import MitCodec

TWO_PI = 2.0 * math.pi


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """math_ops.c: ``(int)((x - x_min) * ((1 << bits) - 1) / span)``: truncated towards zero, not clamped."""
    return int((x - x_min) * float((1 << bits) - 1) / (x_max - x_min))


def pack_reply(out: bytearray, motor_id: int, p: float, v: float, t: float, codec: MitCodec, reply_bytes: int,
               voltage_V: float = 0.0, temperature_C: float = 25.0, error_code: int = 0) -> None:
    """can.c's pack_reply: the bytes a motor sends (C's int -> uint8_t stores keep the low 8 bits)."""
    r = codec.ranges
    p_int = float_to_uint(p, r.p_range[0], r.p_range[1], 16)
    v_int = float_to_uint(v, r.v_range[0], r.v_range[1], 12)
    t_int = float_to_uint(t, r.t_range[0], r.t_range[1], 12)
    out[0] = motor_id & 0xFF
    out[1] = (p_int >> 8) & 0xFF
    out[2] = p_int & 0xFF
    out[3] = (v_int >> 4) & 0xFF
    out[4] = (((v_int & 0xF) << 4) + (t_int >> 8)) & 0xFF
    out[5] = t_int & 0xFF
    if reply_bytes == 7:
        out[6] = float_to_uint(voltage_V, 0.0, VOLTAGE_MAX_V, 8) & 0xFF
    elif reply_bytes == 8:
        out[6] = (int(round(temperature_C)) + 40) & 0xFF
        out[7] = error_code & 0xFF


def encoder_offsets(seed: int | None, n: int) -> list[float]:
    """Per motor, the single-turn zero's offset (rad, rotor angle): drawn from ``seed``, or zeros (None)."""
    if seed is None:
        return [0.0] * n
    rng = random.Random(seed)
    return [rng.uniform(0.0, TWO_PI) for _ in range(n)]


class MotorFirmware:
    """One motor: its mode, last command, CAN timeout and encoder.

    ``reading(mu)`` is what the encoder reports for the plant's motor angle ``mu`` (rad, output side);
    ``law()`` the (p_des, v_des, kp, kd, t_ff) the motor applies, about the plant's angle; ``command`` /
    ``special`` take a frame; ``advance(dt)`` lets plant time pass for the CAN timeout. ``wiring`` (+1, or -1
    for a motor turning the other way round) is the sign between the plant's angle and the firmware's.
    """

    __slots__ = ("codec", "variant", "reply_bytes", "timeout_s", "gear_ratio", "enabled", "cmd", "since_cmd_s",
                 "_offset", "_powered", "peak_torque", "timeouts", "wiring")

    def __init__(self, motor_type: dict, codec: MitCodec, single_turn_offset_rad: float | None, wiring: int = 1):
        self.codec = codec
        self.variant = FIRMWARE_VARIANTS[motor_type.firmware]
        self.reply_bytes = self.variant.reply_bytes
        self.timeout_s = motor_type.can_timeout_s
        self.gear_ratio = motor_type.encoder_gear_ratio
        self.enabled = False
        self.cmd = [0.0] * 5                 # p_des, v_des, kp, kd, t_ff (encoder frame)
        self.since_cmd_s = math.inf          # plant time since the last regular command
        self._offset = single_turn_offset_rad   # None: reads the plant's angle
        self._powered = None                 # encoder reading - plant angle (rad), fixed at power-up
        self.peak_torque = -math.inf         # the largest torque since the last command (peak-current reply)
        self.timeouts = 0                    # times the CAN timeout zeroed the commands
        self.wiring = wiring                 # +1, or -1: the motor turns the other way round than the plant's mu

    # ------------------------------------------------------------------ encoder
    def power_up(self, mu: float) -> None:
        """The first encoder sample: the turn count starts at 0, or -1 above pi/2 (position_sensor.c)."""
        if self._offset is None:
            self._powered = 0.0
            return
        rotor = self.gear_ratio * self.wiring * mu
        single = math.fmod(rotor + self._offset, TWO_PI)
        single += TWO_PI if single < 0 else 0.0
        first = single - (TWO_PI if single > math.pi / 2 else 0.0)
        self._powered = first / self.gear_ratio - self.wiring * mu

    def reading(self, mu: float) -> float:
        if self._powered is None:
            self.power_up(mu)
        return self.wiring * mu + self._powered

    def velocity(self, dmu: float) -> float:
        """The velocity the firmware reports for the plant's motor velocity ``dmu``."""
        return self.wiring * dmu

    def set_zero(self, mu: float) -> None:
        """FF..FE: the encoder reads 0 here (M_ZERO = the present count)."""
        self._powered = -self.wiring * mu

    # ------------------------------------------------------------------ frames
    def special(self, kind: str, mu: float) -> None:
        if kind == "enter":
            self.enabled = True
        elif kind == "exit":
            self.enabled = False
        else:
            self.set_zero(mu)

    def command(self, data, torque_now: float) -> None:
        """A regular command: unpacked, the timeout counter reset, the peak current restarted from now."""
        self.cmd[:] = self.codec.decode_command(data)
        self.since_cmd_s = 0.0
        self.peak_torque = torque_now

    def advance(self, dt: float) -> None:
        """Plant time passed; past the CAN timeout the firmware zeros its commands (zero_commands)."""
        self.since_cmd_s += dt
        if self.timeout_s > 0 and self.since_cmd_s > self.timeout_s and any(self.cmd):
            self.cmd[:] = (0.0, 0.0, 0.0, 0.0, 0.0)
            self.timeouts += 1

    def law(self, out: list, i: int) -> None:
        """The plant's law inputs of this motor (t_ff, p_des, v_des, kp, kd) into column ``i`` of ``out``
        (an array (5, n)); p_des about the plant's angle, signs in the plant's frame (``wiring``). Off: zeros."""
        if not self.enabled:
            out[0, i] = out[1, i] = out[2, i] = out[3, i] = out[4, i] = 0.0
            return
        p, v, kp, kd, t = self.cmd
        w = self.wiring
        out[0, i], out[1, i], out[2, i], out[3, i], out[4, i] = w * t, w * (p - (self._powered or 0.0)), w * v, kp, kd

    def torque(self, mu: float, dmu: float, limit: float) -> float:
        """The law's torque on this state (Nm, in the firmware's frame), saturated at ``limit``."""
        if not self.enabled:
            return 0.0
        p, v, kp, kd, t = self.cmd
        zeta = kp * (p - self.reading(mu)) + kd * (v - self.wiring * dmu) + t
        return limit if zeta > limit else (-limit if zeta < -limit else zeta)

    @property
    def timeout_cycles(self) -> int:
        return int(round(self.timeout_s * FIRMWARE_LOOP_HZ))

"""The motors' firmware as the arm description names it: reply formats, flash settings, derived ranges.

The MIT protocol carries no scale: a motor maps its positions, velocities, gains and torques with the
ranges in its own flash, so the description must state the same values, by the names the firmware's menu
gives them (Ben Katz's mini-cheetah firmware, github bgkatz/motorcontrol, ``Core/Inc/user_config.h``):

=============  ==========================================  =========================================
flash value    what it sets                                range in the protocol
=============  ==========================================  =========================================
``P_MAX``      position setpoint bound, rad (menu ``p``)   p in [-P_MAX, P_MAX] (P_MIN = -P_MAX)
``V_MAX``      velocity setpoint bound, rad/s (``v``)      v in [-V_MAX, V_MAX]
``KP_MAX``     position gain bound, Nm/rad (``x``)         kp in [0, KP_MAX]
``KD_MAX``     velocity gain bound, Nm s/rad (``d``)       kd in [0, KD_MAX]
``I_MAX``      current limit, A (``l``)                    t in [-I_MAX KT GR, I_MAX KT GR] (output Nm)
``KT``         torque constant, Nm/A (``k``)
``GR``         gear ratio (``g``)
``CAN_TIMEOUT``  40 kHz control cycles (``t``), 0 = none   after it without a command kp, kd, t_ff = 0
=============  ==========================================  =========================================

With the flash empty the firmware uses I_MAX 40, KT 1, GR 1, P_MAX 12.5, V_MAX 65, KP_MAX 500, KD_MAX 5,
CAN_TIMEOUT 1000 (25 ms): a description whose ranges differ reads every value wrongly, silently.

Firmware variants (``motor_types.<type>.firmware``) and their replies (id in byte 0, then position 16 bit,
velocity 12, torque 12):

* ``bgkatz-6``: bgkatz/motorcontrol before July 2023 and the older mbed firmware: 6 bytes.
* ``bgkatz-7``: bgkatz/motorcontrol since commit 08bfade ("added voltage limit", July 2023): 7 bytes, byte 6
  a voltage on a 0..40 V scale (the firmware sends its voltage headroom ``v_max - v_ref``); the torque
  field is the *peak* q-axis current since the last command times KT GR.
* ``cubemars-8``: CubeMars AK / T-motor servo firmware in MIT mode: 8 bytes, byte 6 temperature + 40 (deg
  C), byte 7 an error code. Its ranges are fixed by the firmware (T_MAX instead of I_MAX KT GR).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FIRMWARE_LOOP_HZ = 40_000        # bgkatz: CAN_TIMEOUT counts these control cycles
VOLTAGE_MAX_V = 40.0             # bgkatz-7: byte 6 maps [0, 40] V onto 0..255


@dataclass(frozen=True)
class FirmwareVariant:
    name: str
    reply_bytes: int
    voltage: bool                # byte 6 = voltage (0..40 V scale)
    temperature: bool            # byte 6 = temperature + 40, byte 7 = error code
    peak_current: bool           # the torque field is the peak q current since the last command
    flash_ranges: bool           # torque range from I_MAX KT GR (else T_MAX)
    source: str

    def describe(self) -> str:
        extra = ", voltage byte" if self.voltage else (", temperature and error code" if self.temperature else "")
        return f"{self.name} ({self.reply_bytes}-byte replies{extra}; {self.source})"


FIRMWARE_VARIANTS = {
    "bgkatz-6": FirmwareVariant("bgkatz-6", 6, False, False, False, True,
                                "bgkatz/motorcontrol before July 2023, mbed mini-cheetah firmware"),
    "bgkatz-7": FirmwareVariant("bgkatz-7", 7, True, False, True, True,
                                "bgkatz/motorcontrol since commit 08bfade, July 2023"),
    "cubemars-8": FirmwareVariant("cubemars-8", 8, False, True, False, False,
                                  "CubeMars AK / T-motor servo firmware, MIT mode"),
}
VARIANT_BY_REPLY_BYTES = {v.reply_bytes: v for v in FIRMWARE_VARIANTS.values()}


DERIVED_KEYS = ("p_range", "v_range", "kp_range", "kd_range", "t_range", "reply_bytes")   # added by derived_ranges


def torque_max_Nm(motor_type: dict) -> float:
    """The torque field's bound (output Nm): I_MAX KT GR, or the firmware's fixed T_MAX."""
    if FIRMWARE_VARIANTS[motor_type["firmware"]].flash_ranges:
        return motor_type["I_MAX"] * motor_type["KT"] * motor_type["GR"]
    return motor_type["T_MAX"]


def derived_ranges(motor_type: dict) -> str | None:
    """Add the codec's ranges (``p_range`` .. ``t_range``) and ``reply_bytes`` to a validated motor type in
    place; returns what is wrong with it, or None."""
    variant = FIRMWARE_VARIANTS[motor_type["firmware"]]
    flash = [k for k in ("I_MAX", "KT", "GR") if motor_type.get(k) is None]
    if variant.flash_ranges and flash:
        return (f"firmware {variant.name} maps torques onto +-I_MAX KT GR: missing {', '.join(flash)} "
                f"(as its flash has them)")
    if not variant.flash_ranges and motor_type.get("T_MAX") is None:
        return f"firmware {variant.name} fixes the torque range: missing T_MAX (Nm)"
    t = torque_max_Nm(motor_type)
    motor_type.update(p_range=[-motor_type["P_MAX"], motor_type["P_MAX"]],
                      v_range=[-motor_type["V_MAX"], motor_type["V_MAX"]],
                      kp_range=[0.0, motor_type["KP_MAX"]], kd_range=[0.0, motor_type["KD_MAX"]],
                      t_range=[-t, t], reply_bytes=variant.reply_bytes)
    return None


def firmware_settings(motor_type, can_id: int, master_id: int) -> list[tuple[str, str, str]]:
    """(menu key, setting, value) to enter in one motor's firmware menu (bgkatz's serial setup menu)."""
    variant = FIRMWARE_VARIANTS[motor_type.firmware]
    fmt = lambda x: f"{x:g}"  # noqa: E731
    rows = [("i", "CAN ID", str(can_id)), ("m", "CAN TX ID (master)", str(master_id))]
    if variant.flash_ranges:
        rows += [("g", "GR (gear ratio)", fmt(motor_type.GR)), ("k", "KT (Nm/A)", fmt(motor_type.KT)),
                 ("l", "I_MAX (A)", fmt(motor_type.I_MAX))]
    else:
        rows += [("-", "T_MAX (Nm, fixed by the firmware)", fmt(motor_type.T_MAX))]
    rows += [("p", "P_MAX (rad)", fmt(motor_type.P_MAX)), ("v", "V_MAX (rad/s)", fmt(motor_type.V_MAX)),
             ("x", "KP_MAX (Nm/rad)", fmt(motor_type.KP_MAX)), ("d", "KD_MAX (Nm s/rad)", fmt(motor_type.KD_MAX))]
    timeout = motor_type.can_timeout_s
    if variant.flash_ranges:
        rows.append(("t", "CAN_TIMEOUT (cycles at 40 kHz, 0 = none)", str(int(round(timeout * FIRMWARE_LOOP_HZ)))))
    else:
        rows.append(("-", "CAN timeout (set_can_time_out, ms, 0 = none)", fmt(timeout * 1e3)))
    return rows


def joint_stops_rad(config) -> tuple[np.ndarray, np.ndarray]:
    """The arm's mechanical stops (rad): ``control.joint_lower_rad``/``joint_upper_rad`` widened by
    ``control.joint_stop_margin_rad`` (the plant FMU has them as stiff stops)."""
    margin = config.control.joint_stop_margin_rad
    return (np.asarray(config.control.joint_lower_rad) - margin,
            np.asarray(config.control.joint_upper_rad) + margin)


def motor_reach(config, stops: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Largest |motor angle| (rad) and |motor velocity| (rad/s) within the joint limits (or the joint stops,
    ``stops``) and velocity limits (mu = S theta)."""
    from .belt_graph import BeltGraph

    S = BeltGraph.from_config(config.transmission).structure_matrix()   # as load_arm builds it
    if stops:
        lo, hi = joint_stops_rad(config)
    else:
        lo = np.asarray(config.control.joint_lower_rad)
        hi = np.asarray(config.control.joint_upper_rad)
    reach_p = np.maximum(np.maximum(S, 0) @ hi + np.minimum(S, 0) @ lo,
                         -(np.minimum(S, 0) @ hi + np.maximum(S, 0) @ lo))
    reach_v = np.abs(S) @ np.asarray(config.control.max_velocity_rad_s)
    return reach_p, reach_v

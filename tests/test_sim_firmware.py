"""The simulated firmware against bgkatz/motorcontrol's code: wrapping replies, truncation, reply variants,
the CAN timeout, the encoder's power-up reading."""
from __future__ import annotations

import dataclasses
import math

import pytest

from beltarmd.description import sections as sec
from beltarmd.description.config import BUILTIN_MOTOR_TYPES
from beltarmd.io.can import mit
from beltarmd.io.can.mit import MitCodec
from beltarmd.sim.firmware import MotorFirmware, encoder_offsets, float_to_uint, pack_reply

TYPE = sec.build(sec.MotorTypeConfig, BUILTIN_MOTOR_TYPES["beltarm-6nm"])          # bgkatz-7, P_MAX 25, V_MAX 200, +-8 Nm
CODEC = MitCodec.from_config(TYPE)


def packed(p, v=0.0, t=0.0, reply_bytes=7, voltage_V=24.0):
    out = bytearray(8)
    pack_reply(out, 1, p, v, t, CODEC, reply_bytes, voltage_V)
    return out[:reply_bytes]


def test_float_to_uint_truncates_and_does_not_clamp():
    assert float_to_uint(0.0, -200.0, 200.0, 12) == 2047          # 2047.5 truncated: reads -0.049 rad/s
    assert float_to_uint(25.0 + 1.0, -25.0, 25.0, 16) == 66845    # beyond the range: no clamp
    assert float_to_uint(-25.0 - 1.0, -25.0, 25.0, 16) == -1310   # towards zero, negative


def test_position_beyond_p_max_wraps_round():
    _, p, _, _ = CODEC.decode_reply(packed(26.0))
    assert p == pytest.approx(-24.0, abs=2 * CODEC.p.quantum)     # 26 rad reads as -24 rad
    _, p, _, _ = CODEC.decode_reply(packed(-25.5))
    assert p == pytest.approx(24.5, abs=2 * CODEC.p.quantum)
    # only within a quantum of the rim does a value land on a rim code
    p_i, _, _ = mit.reply_ints(packed(25.0 - 0.5 * CODEC.p.quantum))
    assert p_i == mit.P_MAX_INT - 1


def test_torque_beyond_its_range_spills_into_the_velocity():
    v_in, t_in = 1.0, 8.5                        # 8.5 Nm on a +-8 Nm field: t_int 4222 > 4095
    _, _, v_clean, _ = CODEC.decode_reply(packed(0.0, v_in, 0.0))
    _, _, v_spilt, t_wrapped = CODEC.decode_reply(packed(0.0, v_in, t_in))
    assert v_spilt == pytest.approx(v_clean + CODEC.v.quantum, abs=1e-9)   # t_int >> 8 = 16: +1 in v's low nibble
    assert t_wrapped < -7.5                                              # the torque wraps to the bottom


def test_reply_variants_and_voltage_byte():
    assert len(packed(0.1, reply_bytes=6)) == 6
    seven = packed(0.1, reply_bytes=7, voltage_V=24.0)
    assert mit.reply_voltage_V(seven) == pytest.approx(24.0, abs=40.0 / 255)
    eight = bytearray(8)
    pack_reply(eight, 1, 0.1, 0.0, 0.0, CODEC, 8, temperature_C=31.0)
    assert mit.reply_temperature_C(eight) == 31.0 and mit.reply_error_code(eight) == 0


def test_can_timeout_makes_the_motor_limp_and_zero_disables_it():
    command = bytearray(8)
    CODEC.encode_command(command, 0.5, 0.0, 50.0, 1.0, 2.0)
    fw = MotorFirmware(TYPE, CODEC, None)
    fw.special("enter", 0.0)
    fw.command(command, 0.0)
    for _ in range(24):
        fw.advance(1e-3)
    assert fw.torque(0.5, 0.0, 6.0) == pytest.approx(2.0, abs=0.1)     # 24 ms: still the command
    fw.advance(2e-3)
    assert fw.torque(0.0, 1.0, 6.0) == 0.0 and fw.timeouts == 1         # past 25 ms: kp, kd, t_ff zeroed
    fw.command(command, 0.0)
    assert fw.torque(0.5, 0.0, 6.0) == pytest.approx(2.0, abs=0.1)     # the next command applies again
    never = MotorFirmware(dataclasses.replace(TYPE, can_timeout_s=0.0), CODEC, None)
    never.special("enter", 0.0)
    never.command(command, 0.0)
    never.advance(10.0)
    assert never.torque(0.5, 0.0, 6.0) == pytest.approx(2.0, abs=0.1)  # CAN_TIMEOUT 0: for ever
    assert MotorFirmware(TYPE, CODEC, None).timeout_cycles == 1000


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_encoder_reads_its_single_turn_angle_plus_an_unknown_offset(seed):
    offsets = encoder_offsets(seed, 4)
    assert offsets != encoder_offsets(seed + 1, 4) and all(0 <= o < 2 * math.pi for o in offsets)
    for offset, mu0 in zip(offsets, (0.0, 3.0, -7.0, 12.0)):
        fw = MotorFirmware(TYPE, CODEC, offset)
        first = fw.reading(mu0)
        assert -1.5 * math.pi < first <= 0.5 * math.pi                     # position_sensor.c's first sample
        assert math.remainder(first - mu0 - offset, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert fw.reading(mu0 + 10.0) - first == pytest.approx(10.0)       # multi-turn from there on
    assert MotorFirmware(TYPE, CODEC, None).reading(3.0) == 3.0              # no offsets: the plant's angle


def test_simulated_arm_answers_in_its_firmware_reply_length(write_config, tmp_path):
    """An arm of 6-byte motors: the compiled simulated arm sends 6 bytes and the daemon's bus takes them."""
    import numpy as np

    from beltarmd.description.config import load_config
    from sim_support import Rig

    def edit(data):
        data["motor_types"] = {"old": {"firmware": "bgkatz-6", "P_MAX": 25.0, "V_MAX": 200.0, "KP_MAX": 500.0,
                                       "KD_MAX": 5.0, "I_MAX": 40.0, "KT": 0.2, "GR": 1.0}}
        for m in data["motors"]:
            m["type"] = "old"
    config = load_config(write_config(edit))
    rig = Rig(config)
    try:
        state = rig.tick()
        assert state.fresh.all() and np.isnan(state.voltage).all()
        assert rig.mb.stats.rejected == 0 and rig.mb.last_reply_bytes == [6, 6, 6, 6]
    finally:
        rig.close()

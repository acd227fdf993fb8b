"""The MIT-protocol codec against hand-computed frames, extremes, saturation and the special frames."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from beltarmd.description import sections as sec
from beltarmd.description.config import BUILTIN_MOTOR_TYPES
from beltarmd.io.can import mit
from beltarmd.io.can.mit import MitCodec, MitRanges

# AK80-6 V2 ranges, the usual reference for MIT frames: p +-12.5 rad, v +-50 rad/s, kp 0..500, kd 0..5, t +-12 Nm
AK = MitCodec.from_config(sec.build(sec.MotorTypeConfig, BUILTIN_MOTOR_TYPES["ak80-6-v2"]))


def command(codec, *values):
    out = bytearray(8)
    saturated = codec.encode_command(out, *values)
    return bytes(out), saturated


def test_ak80_ranges_are_the_published_ones():
    assert AK.ranges == MitRanges((-12.5, 12.5), (-50.0, 50.0), (0.0, 500.0), (0.0, 5.0), (-12.0, 12.0))


def test_zero_command_by_hand():
    # p: 12.5 * 65535 / 25 = 32767.5 -> 32768 = 0x8000; v: 2047.5 -> 2048 = 0x800; t likewise; kp = kd = 0
    assert command(AK, 0.0, 0.0, 0.0, 0.0, 0.0) == (bytes.fromhex("8000800000000800"), 0)


def test_mid_command_by_hand():
    # p = 1: 13.5 * 2621.4 = 35388.9 -> 35389 = 0x8A3D; v = -10: 40 * 40.95 = 1638 = 0x666;
    # kp = 100: 819 = 0x333; kd = 1: 819 = 0x333; t = 3: 15 * 4095 / 24 = 2559.375 -> 2559 = 0x9FF
    assert command(AK, 1.0, -10.0, 100.0, 1.0, 3.0) == (bytes.fromhex("8A3D666333333 9FF".replace(" ", "")), 0)


def test_extreme_commands_by_hand():
    assert command(AK, 12.5, 50.0, 500.0, 5.0, 12.0) == (b"\xff" * 8, 0)
    assert command(AK, -12.5, -50.0, 0.0, 0.0, -12.0) == (b"\x00" * 8, 0)


def test_out_of_range_saturates_and_counts_never_wraps():
    frame, saturated = command(AK, 13.0, -51.0, 600.0, -1.0, 1e6)
    assert saturated == 5
    assert frame == bytes.fromhex("FFFF00 0FFF 000F FF".replace(" ", ""))  # p max, v min, kp max, kd min, t max
    p, v, kp, kd, t = AK.decode_command(frame)
    assert (p, v, kp, kd, t) == (12.5, -50.0, 500.0, 0.0, 12.0)
    # just beyond the rim is still the rim, not the other end
    assert AK.decode_command(command(AK, 12.5 + 1e-9, 0, 0, 0, 0)[0])[0] == 12.5
    assert AK.decode_command(command(AK, -12.5 - 1e-9, 0, 0, 0, 0)[0])[0] == -12.5


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(bad):
    with pytest.raises(ValueError, match="finite"):
        command(AK, 0.0, 0.0, 0.0, 0.0, bad)


def test_reply_by_hand():
    out = bytearray(8)
    assert AK.encode_reply(out, 3, 0.0, 0.0, 0.0, temperature_C=30, error_code=0) == 0
    assert bytes(out) == bytes.fromhex("0380008008004600")   # id, p 0x8000, v 0x800, t 0x800, 30+40, ok
    motor_id, p, v, t = AK.decode_reply(out)
    assert motor_id == 3
    assert abs(p) <= AK.p.quantum / 2 and abs(v) <= AK.v.quantum / 2 and abs(t) <= AK.t.quantum / 2
    assert mit.reply_temperature_C(out) == 30.0 and mit.reply_error_code(out) == 0
    # the 6-byte mini-cheetah reply decodes alike, without temperature and error code
    assert AK.decode_reply(out[:6]) == (motor_id, p, v, t)
    assert math.isnan(mit.reply_temperature_C(out[:6])) and mit.reply_error_code(out[:6]) == -1


def test_reply_saturation_is_at_the_rim_and_flagged():
    out = bytearray(8)
    assert AK.encode_reply(out, 1, 30.0, -80.0, 0.0) == 2
    assert mit.reply_at_rim(*mit.reply_ints(out))
    assert AK.decode_reply(out)[1:3] == (12.5, -50.0)
    AK.encode_reply(out, 1, 1.0, 2.0, 3.0)
    assert not mit.reply_at_rim(*mit.reply_ints(out))


def test_special_frames():
    assert mit.ENTER_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert mit.EXIT_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert mit.SET_ZERO == bytes.fromhex("FFFFFFFFFFFFFFFE")
    assert [mit.special_kind(f) for f in (mit.ENTER_MOTOR_MODE, mit.EXIT_MOTOR_MODE, mit.SET_ZERO)] == \
        ["enter", "exit", "zero"]
    assert mit.special_kind(b"\xff" * 8) is None                  # all ones is a (saturated) command
    assert mit.special_kind(mit.ENTER_MOTOR_MODE[:6]) is None
    assert mit.special_kind(bytes.fromhex("8000800000000800")) is None


def test_a_command_never_reads_as_a_special_frame():
    # every field at its top and t's low byte FC: the encoder gives kd one quantum less
    t = AK.t.decode(0xFFC)
    frame, _ = command(AK, 12.5, 50.0, 500.0, 5.0, t)
    assert mit.special_kind(frame) is None
    p, v, kp, kd, t2 = AK.decode_command(frame)
    assert kd == pytest.approx(5.0 - AK.kd.quantum) and t2 == pytest.approx(t)


def test_quanta():
    q = AK.quanta()
    assert q["position"] == pytest.approx(25 / 65535)
    assert q["velocity"] == pytest.approx(100 / 4095)
    assert q["torque"] == pytest.approx(24 / 4095)


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(p=st.floats(-12.5, 12.5, **finite), v=st.floats(-50, 50, **finite), kp=st.floats(0, 500, **finite),
       kd=st.floats(0, 5, **finite), t=st.floats(-12, 12, **finite))
def test_round_trip_within_half_a_quantum(p, v, kp, kd, t):
    frame, saturated = command(AK, p, v, kp, kd, t)
    assert saturated == 0
    back = AK.decode_command(frame)
    fields = (AK.p, AK.v, AK.kp, AK.kd, AK.t)
    for x, y, f in zip((p, v, kp, kd, t), back, fields):
        # half a quantum, except where the special-frame guard took one kd quantum
        assert abs(x - y) <= f.quantum * (1.5 if f is AK.kd else 0.5) + 1e-12
    out = bytearray(8)
    AK.encode_reply(out, 2, p, v, t)
    _, p2, v2, t2 = AK.decode_reply(out)
    assert abs(p2 - p) <= AK.p.quantum / 2 + 1e-12 and abs(v2 - v) <= AK.v.quantum / 2 + 1e-12
    assert abs(t2 - t) <= AK.t.quantum / 2 + 1e-12


def test_codecs_follow_the_config_types(config):
    codecs = mit.codecs_for(config)
    assert len(codecs) == 4
    for codec, motor in zip(codecs, config.motors):
        assert list(codec.ranges.p_range) == list(config.motor_types[motor.type].p_range)


def test_firmware_truncation_of_replies():
    # the firmware's float_to_uint truncates: 0 rad/s is code 2047 (-half a quantum), 0 rad code 32767
    out = bytearray(8)
    AK.encode_reply(out, 1, 0.0, 0.0, 0.0, truncate=True)
    assert mit.reply_ints(out) == (32767, 2047, 2047)
    for x in (0.0, 1.234, -7.7, 12.49):
        AK.encode_reply(out, 1, x, 0.0, 0.0, truncate=True)
        p = AK.decode_reply(out)[1]
        assert -AK.p.quantum < p - x <= 1e-12          # within one quantum, never above

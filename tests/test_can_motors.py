"""MotorBus against motors played by hand on python-can `virtual` buses: matching, checks, counters."""
from __future__ import annotations

import errno
import time
import uuid

import can
import numpy as np
import pytest

from beltarmd.io.can.mit import ENTER_MOTOR_MODE, SET_ZERO, MitCodec
from beltarmd.io.can.motors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, MotorBus, open_buses

ZEROS = np.zeros(4)


@pytest.fixture
def rig(config):
    """(MotorBus, {bus name: the motors' side of that bus}, codecs) on fresh virtual channels."""
    channels = {name: f"test-{name}-{uuid.uuid4().hex[:8]}" for name in config.buses}
    buses = open_buses(config, channels, "virtual")
    peers = {name: can.Bus(interface="virtual", channel=ch) for name, ch in channels.items()}
    mb = MotorBus(config, buses)
    codecs = [MitCodec.from_config(config.motor_types[m.type]) for m in config.motors]
    yield mb, peers, codecs
    mb.close()
    for bus in list(buses.values()) + list(peers.values()):
        bus.shutdown()


def reply(codec, motor_id, p, v=0.0, t=0.0, dlc=7, arbitration_id=0):
    """A reply as the default motors' firmware (bgkatz-7) sends it: 7 bytes, voltage 24 V."""
    data = bytearray(8)
    codec.encode_reply(data, motor_id, p, v, t, 31.0, 0, reply_bytes=dlc if dlc in (6, 7, 8) else 8, voltage_V=24.0)
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, dlc=dlc, data=data[:dlc])


def answer_all(config, peers, codecs, positions, skip=(), dlc=7):
    for i, m in enumerate(config.motors):
        if i not in skip:
            peers[m.bus].send(reply(codecs[i], m.can_id, positions[i], dlc=dlc))


def test_commands_reach_each_motor_on_its_bus(config, rig):
    mb, peers, codecs = rig
    p = np.array([0.1, -0.2, 0.3, -0.4])
    mb.send_commands(p, ZEROS + 1.0, ZEROS + 10.0, ZEROS + 0.5, ZEROS - 0.25)
    for i, m in enumerate(config.motors):
        msg = peers[m.bus].recv(1.0)
        assert msg.arbitration_id == m.can_id and msg.dlc == 8
        got = codecs[i].decode_command(msg.data)
        quanta = list(codecs[i].quanta().values())   # p, v, kp, kd, t
        for value, want, q in zip(got, (p[i], 1.0, 10.0, 0.5, -0.25), quanta):
            assert abs(value - want) <= q / 2 + 1e-12
    for bus in peers.values():
        assert bus.recv(0.0) is None              # one frame per motor, nothing else


def test_replies_matched_by_id_and_timestamped(config, rig):
    mb, peers, codecs = rig
    positions = [0.5, 1.0, 1.5, 2.0]
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    before = time.monotonic()
    # answer in reverse order: matching is by the id in byte 0
    for i in reversed(range(4)):
        m = config.motors[i]
        peers[m.bus].send(reply(codecs[i], m.can_id, positions[i], v=float(i), t=0.5))
    state = mb.read(time.monotonic() + 1.0)
    assert state.fresh.all()
    np.testing.assert_allclose(state.position, positions, atol=codecs[0].p.quantum)
    np.testing.assert_allclose(state.velocity, [0, 1, 2, 3], atol=codecs[0].v.quantum)
    np.testing.assert_allclose(state.torque, 0.5, atol=codecs[0].t.quantum)
    assert (state.stamp >= before - 0.01).all() and (state.stamp <= time.monotonic()).all()
    np.testing.assert_allclose(state.voltage, 24.0, atol=40.0 / 255)     # 7-byte replies: the voltage byte
    assert np.isnan(state.temperature).all() and (state.error_code == -1).all()
    assert mb.stats.missing.sum() == 0 and mb.stats.rejected == 0
    assert mb.health(1).buses == {"can0": "ok", "can1": "ok"}


def test_eight_byte_firmware_reports_temperature(write_config):
    from beltarmd.description.config import load_config

    def edit(data):
        data["motor_types"] = {"ak": {"firmware": "cubemars-8", "P_MAX": 25.0, "V_MAX": 200.0, "KP_MAX": 500.0,
                                      "KD_MAX": 5.0, "T_MAX": 8.0}}
        for m in data["motors"]:
            m["type"] = "ak"
    config = load_config(write_config(edit))
    channels = {name: f"test-{name}-{uuid.uuid4().hex[:8]}" for name in config.buses}
    buses = open_buses(config, channels, "virtual")
    peers = {name: can.Bus(interface="virtual", channel=ch) for name, ch in channels.items()}
    codecs = [MitCodec.from_config(config.motor_types["ak"])] * 4
    try:
        with MotorBus(config, buses) as mb:
            mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
            answer_all(config, peers, codecs, [0.1] * 4, dlc=8)
            state = mb.read(time.monotonic() + 1.0)
            assert state.fresh.all() and (state.temperature == 31.0).all() and (state.error_code == 0).all()
            assert np.isnan(state.voltage).all()
    finally:
        for bus in list(buses.values()) + list(peers.values()):
            bus.shutdown()


def test_reply_of_another_firmware_is_named_once_with_the_remedy(config, rig, caplog):
    mb, peers, codecs = rig
    for _ in range(3):
        mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
        answer_all(config, peers, codecs, [0.1] * 4, dlc=6)      # flashed before July 2023: 6 bytes
        state = mb.read(time.monotonic() + 0.02)
        assert not state.fresh.any()
    assert mb.stats.rejected_length == {"can0": 6, "can1": 6}
    named = [r.getMessage() for r in caplog.records if "6-byte replies" in r.getMessage()]
    assert len(named) == 4                                       # once per motor
    assert "motor m1 (bus can0, id 1)" in named[0] or any("motor m1 (bus can0" in t for t in named)
    assert all("firmware: bgkatz-6" in t for t in named)


def test_wrapped_position_beyond_the_joint_stops_is_rejected(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.0] * 4)
    mb.read(time.monotonic() + 1.0)
    time.sleep(0.3)        # long enough that any jump within the velocity range would be plausible
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    # motor 1 beyond +P_MAX (25 rad) reads wrapped round, near -25 rad: beyond what the joint stops allow
    answer_all(config, peers, codecs, [-24.0, 0.0, 0.0, 0.0])
    state = mb.read(time.monotonic() + 0.05)
    assert state.fresh.tolist() == [False, True, True, True]
    assert mb.stats.rejected_range.tolist() == [1, 0, 0, 0]


def test_missing_reply_waits_for_the_deadline_only(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.1] * 4, skip={0})    # motor 0 (bus can0) silent
    t0 = time.monotonic()
    state = mb.read(t0 + 0.02)
    assert 0.02 <= time.monotonic() - t0 < 5.0                  # waited for the deadline (and did not hang)
    assert state.fresh.tolist() == [False, True, True, True]   # the other bus was not held up
    assert mb.stats.missing.tolist() == [1, 0, 0, 0]


def test_a_rejected_reply_is_an_answer_nothing_better_is_waited_for(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.1] * 4, skip={0})
    peers["can0"].send(reply(codecs[0], 1, 1000.0))             # motor 0 answers at the rim of its range
    t0 = time.monotonic()
    state = mb.read(t0 + 60.0)
    assert time.monotonic() - t0 < 30.0                         # every motor answered: not the deadline
    assert state.fresh.tolist() == [False, True, True, True]
    assert mb.stats.rejected_range.tolist() == [1, 0, 0, 0] and mb.stats.missing.tolist() == [1, 0, 0, 0]


def test_late_reply_is_counted_and_not_used(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.1] * 4, skip={2})
    mb.read(time.monotonic() + 0.01)
    peers["can1"].send(reply(codecs[2], 3, 0.7))                # after the deadline
    time.sleep(0.01)
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.2] * 4)
    state = mb.read(time.monotonic() + 1.0)
    assert mb.stats.late.tolist() == [0, 0, 1, 0]
    assert state.position[2] == pytest.approx(0.2, abs=1e-3)


def test_bad_replies_are_rejected_and_counted(config, rig):
    mb, peers, codecs = rig
    c = codecs[0]
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.0] * 4)
    mb.read(time.monotonic() + 1.0)
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    bus0 = peers["can0"]
    bus0.send(reply(c, 1, 0.01, dlc=3))                        # truncated
    bus0.send(reply(c, 9, 0.01))                               # id 9: no such motor on can0
    bus0.send(reply(c, 3, 0.01))                               # motor 3 lives on can1
    bus0.send(reply(c, 1, 0.01, arbitration_id=0x123))         # not the master id
    bus0.send(reply(c, 1, 1000.0))                             # position saturated at the rim
    bus0.send(reply(c, 1, 10.0))                               # 10 rad in a millisecond: implausible
    bus0.send(can.Message(arbitration_id=0, is_extended_id=False, is_error_frame=True, dlc=8, data=bytes(8)))
    state = mb.read(time.monotonic() + 0.02)
    assert not state.fresh[0] and not state.fresh[1]
    s = mb.stats
    assert s.rejected_length == {"can0": 1, "can1": 0}
    assert s.unknown_id == {"can0": 3, "can1": 0}
    assert s.rejected_range.tolist() == [1, 0, 0, 0]
    assert s.rejected_implausible.tolist() == [1, 0, 0, 0]
    assert s.error_frames == {"can0": 1, "can1": 0} and s.bus_off == {"can0": 0, "can1": 0}
    assert s.rejected == 3
    assert state.position[0] == pytest.approx(0.0, abs=c.p.quantum)   # the last valid value stays


def test_duplicate_reply_keeps_the_later_one(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    peers["can0"].send(reply(codecs[0], 1, 0.1))
    peers["can0"].send(reply(codecs[0], 1, 0.102))
    answer_all(config, peers, codecs, [0.1] * 4, skip={0})
    time.sleep(0.005)
    state = mb.read(time.monotonic() + 0.01)
    assert mb.stats.duplicate[0] == 1 and state.position[0] == pytest.approx(0.102, abs=codecs[0].p.quantum)


def test_bus_off_from_error_frames(config, rig):
    mb, peers, codecs = rig
    error = lambda cls: can.Message(arbitration_id=cls, is_error_frame=True, dlc=8, data=bytes(8))  # noqa: E731
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    peers["can1"].send(error(CAN_ERR_BUSOFF))
    answer_all(config, peers, codecs, [0.1] * 4, skip={2, 3})
    mb.read(time.monotonic() + 0.01)
    assert mb.health(1).buses["can1"] == "bus-off" and mb.health(1).buses["can0"] == "ok"
    assert mb.stats.bus_off == {"can0": 0, "can1": 1}
    peers["can1"].send(error(CAN_ERR_RESTARTED))
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    mb.read(time.monotonic() + 0.005)
    assert mb.health(1).buses["can1"] in ("ok", "silent")


def test_silent_bus(config, rig):
    mb, peers, codecs = rig
    for _ in range(2):
        mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
        answer_all(config, peers, codecs, [0.1] * 4, skip={2, 3})
        mb.read(time.monotonic() + 0.04)
    assert mb.health(1).buses == {"can0": "ok", "can1": "silent"}


class _FullBus(can.BusABC):
    """A bus whose transmit queue is always full (socketcan's ENOBUFS)."""

    def __init__(self, inner):
        super().__init__(channel=inner.channel_info)
        self.inner = inner

    def send(self, msg, timeout=None):
        raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False


def test_enobufs_is_counted_not_fatal(config, rig):
    mb, peers, codecs = rig
    full = _FullBus(mb.buses["can0"])
    mb2 = MotorBus(config, {"can0": full, "can1": mb.buses["can1"]})
    mb2.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    assert mb2.stats.enobufs == {"can0": 2, "can1": 0}
    assert peers["can1"].recv(1.0) is not None                  # the other bus still got its commands
    mb2.close()


def test_saturated_commands_counted_nan_refused(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(np.array([100.0, 0, 0, 0]), ZEROS, ZEROS, ZEROS, np.array([0, 0, 0, -50.0]))
    assert mb.stats.saturated.tolist() == [1, 0, 0, 1]
    with pytest.raises(ValueError, match="motor m2"):
        mb.send_commands(np.array([0, np.nan, 0, 0]), ZEROS, ZEROS, ZEROS, ZEROS)


def test_special_frames_to_every_motor(config, rig):
    mb, peers, codecs = rig
    mb.enable()
    got = {name: [bus.recv(1.0) for _ in range(2)] for name, bus in peers.items()}
    for name, msgs in got.items():
        assert all(bytes(m.data) == ENTER_MOTOR_MODE for m in msgs)
        assert sorted(m.arbitration_id for m in msgs) == sorted(
            mm.can_id for mm in config.motors if mm.bus == name)
    answer_all(config, peers, codecs, [0.1] * 4)
    assert mb.read(time.monotonic() + 1.0).fresh.all()
    mb.set_zero()
    assert bytes(peers["can0"].recv(1.0).data) == SET_ZERO
    answer_all(config, peers, codecs, [5.0] * 4)   # after zeroing a position jump is expected
    assert mb.read(time.monotonic() + 1.0).fresh.all()
    assert mb.stats.rejected_implausible.sum() == 0


def test_link_down_on_send_marks_bus_off(config, rig):
    mb, peers, codecs = rig

    class DownBus(_FullBus):
        def send(self, msg, timeout=None):
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)

    mb2 = MotorBus(config, {"can0": mb.buses["can0"], "can1": DownBus(mb.buses["can1"])})
    mb2.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    assert mb2.stats.send_errors == {"can0": 0, "can1": 2} and mb2.stats.enobufs == {"can0": 0, "can1": 0}
    assert mb2.health(1).buses["can1"] == "bus-off" and mb2.stats.bus_off["can1"] == 1
    mb2.close()


def test_collect_waits_only_for_the_expected_motors(config, rig):
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.1] * 4, skip={0})    # motor 0 silent, not expected
    t0 = time.monotonic()
    state = mb.read(t0 + 5.0, expect=[False, True, True, True])
    assert time.monotonic() - t0 < 2.5                          # did not wait for motor 0's deadline
    assert state.fresh.tolist() == [False, True, True, True]
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.1] * 4)                 # motor 0 back: its reply is still taken
    time.sleep(0.01)
    state = mb.read(time.monotonic() + 0.5, expect=[False, True, True, True])
    assert state.fresh.all()


def test_replies_there_are_taken_when_no_motor_is_awaited(config, rig):
    """In FAULT after a stall that silenced every motor past the watchdog, the loop awaits none of them; the
    replies that come back must still reach the record (the operator sees the arm stop), not sit unread."""
    mb, peers, codecs = rig
    mb.send_commands(ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)
    answer_all(config, peers, codecs, [0.2] * 4)
    time.sleep(0.01)
    t0 = time.monotonic()
    state = mb.read(t0 + 5.0, expect=[False] * 4)
    assert time.monotonic() - t0 < 2.5
    assert state.fresh.all() and np.allclose(state.position, 0.2, atol=1e-3)


def test_write_of_the_record_block_is_send_commands(config):
    """The loop's path: the law's Command's (5, 4) MIT command block, all motors in one pass."""
    from beltarmd.control.record import Command
    rec = Command()
    rec.motor_angle_cmd[:] = [0.1, -0.2, 0.3, 0.0]
    rec.motor_velocity_cmd[:] = [1.0, 0.0, -1.0, 2.0]
    rec.motor_kp[:] = 5.0
    rec.motor_kd[:] = 0.2
    rec.motor_torque_cmd[:] = [0.5, -0.5, 1.0, 0.0]
    frames = []
    for send in ("block", "rows"):
        buses = {name: can.Bus(interface="virtual", channel=f"rec-{send}-{name}") for name in config.buses}
        mb = MotorBus(config, buses)
        if send == "block":
            mb.write(rec.mit)
            mb.flush()
        else:
            mb.send_commands(*rec.mit)
        frames.append([bytes(m.data) for m in mb._commands])
        mb.close()
        for bus in buses.values():
            bus.shutdown()
    assert frames[0] == frames[1] and any(f != bytes(8) for f in frames[0])

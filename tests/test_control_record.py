"""The single-writer records and the law's discipline: ``estimate(motors, timing)`` reads the loop's records
and writes only the law's Estimate, ``control(estimate)`` writes only the law's Command; the state message is
assembled from the records (versioned, no simulator field)."""
import numpy as np
import pytest

from beltarmd.control.controller import Controller
from beltarmd.control.operating_modes import Mode
from beltarmd.control.record import (COMMAND_ROWS, FIELD_DOC, FLAG_ENABLE, FLAG_FAULT, FLAG_LIMIT_ACTIVE,
                                     FLAG_MOTORS_ON, FLAG_REPLY_MISSING, MIT_ROWS, STATE_DTYPE, STATE_VERSION,
                                     Command, Estimate, MotorState, StateMessage, Timing)
from beltarmd.io.zenoh_interface import decode_state


def measured(arm, theta, theta_dot=np.zeros(4), t_s=0.0) -> tuple[MotorState, Timing]:
    motors, timing = MotorState(), Timing()
    S = arm.transmission.S
    motors.motor_angle[:] = S @ theta
    motors.motor_velocity[:] = S @ theta_dot
    timing.time_s[0], timing.stamp_ns[0] = t_s, int(1e9 + t_s * 1e9)
    motors.motor_fresh[:] = 1
    return motors, timing


def test_views_write_the_records_and_rows_are_one_block():
    command = Command()
    command.motor_kd[:] = [1.0, 2.0, 3.0, 4.0]
    command.reference_joint_angle[2] = 0.5
    command.flags[0] = 9
    back = np.frombuffer(command.buffer.tobytes(), Command.DTYPE)[0]
    assert back["motor_kd"].tolist() == [1.0, 2.0, 3.0, 4.0] and back["reference_joint_angle"][2] == 0.5
    assert back["flags"] == 9
    assert np.shares_memory(command.all_rows, command.buffer) and command.all_rows.shape == (len(COMMAND_ROWS), 4)
    np.testing.assert_array_equal(command.mit[MIT_ROWS.index("motor_kd")], [1.0, 2.0, 3.0, 4.0])


def test_the_state_message_is_assembled_from_the_records_and_versioned():
    timing, motors, estimate, command = Timing(), MotorState(), Estimate(), Command()
    message = StateMessage(timing, motors, estimate, command)
    assert STATE_DTYPE.names[0] == "version" and "joint_angle_true" not in STATE_DTYPE.names
    assert set(FIELD_DOC) == set(STATE_DTYPE.names)
    timing.stamp_ns[0], timing.overrun_streak[0] = 123, 7
    estimate.joint_angle[:] = [1, 2, 3, 4]
    command.motor_torque_cmd[:] = [0.5, 0, 0, -0.5]
    command.mode[0], command.flags[0] = Mode.HOLD, FLAG_ENABLE | FLAG_LIMIT_ACTIVE
    motors.motor_voltage[:] = 24.0
    motors.motor_error[:] = -1
    motors.flags[0] = FLAG_MOTORS_ON
    s = decode_state(message.assemble(goal_id=5).tobytes())
    assert s["version"] == STATE_VERSION and s["seq"] == 1 and s["goal_id"] == 5 and s["mode"] == "HOLD"
    assert s["flags"] == FLAG_ENABLE | FLAG_LIMIT_ACTIVE | FLAG_MOTORS_ON
    assert s["stamp_ns"] == 123 and s["overrun_streak"] == 7 and s["joint_angle"] == [1, 2, 3, 4]
    assert s["motor_torque_cmd"] == [0.5, 0, 0, -0.5] and s["motor_voltage"] == [24.0] * 4
    assert s["motor_error"] == [-1] * 4
    assert decode_state(message.assemble(0).tobytes())["seq"] == 2


def test_decode_refuses_another_version_or_size():
    payload = bytearray(StateMessage(Timing(), MotorState(), Estimate(), Command()).tobytes())
    with pytest.raises(ValueError, match=f"version 2 and {len(payload)} bytes.*version {STATE_VERSION} of"):
        decode_state(bytes([2, 0]) + bytes(payload[2:]))
    with pytest.raises(ValueError, match=f"{len(payload) + 30} bytes"):
        decode_state(bytes(payload) + bytes(30))


def test_estimate_and_control_write_only_the_laws_own_records(arm):
    c = Controller(arm)
    theta = np.array([0.2, -0.1, 0.3, 0.05])
    motors, timing = measured(arm, theta)
    before = motors.buffer.tobytes() + timing.buffer.tobytes()
    estimate = c.estimate(motors, timing)
    assert estimate is c.estimated
    out = c.control(estimate)                         # DISABLED: joint state out, motors off, command zero
    assert out is c.command
    assert motors.buffer.tobytes() + timing.buffer.tobytes() == before   # the inputs are not written
    np.testing.assert_allclose(estimate.joint_angle, theta, atol=1e-12)
    assert out.mode[0] == Mode.DISABLED and not out.flags[0] & FLAG_ENABLE
    assert not out.mit.any()
    c.enable()
    timing.time_s[0] = 1e-3
    out = c.control(c.estimate(motors, timing))
    assert out.mode[0] == Mode.HOLD and out.flags[0] & FLAG_ENABLE
    # the full MIT command, built in the controller: kp = control.motor_stiffness_Nm_rad about p_des = the
    # motor angle predicted at the command's time (at rest: the measured one), kd = the motors' damping
    # about v_des = S theta_dot_ref (= 0 holding), t_ff = the filtered motor torques
    np.testing.assert_allclose(out.motor_angle_cmd, motors.motor_angle, atol=1e-12)
    np.testing.assert_array_equal(out.motor_kp, arm.config.control.motor_stiffness_Nm_rad)
    assert out.motor_kp.any()
    np.testing.assert_array_equal(out.motor_kd, arm.config.control.motor_damping_Nms_rad)
    np.testing.assert_allclose(out.motor_velocity_cmd, 0.0)
    np.testing.assert_allclose(out.reference_joint_angle, theta, atol=1e-12)   # holds where it was enabled
    # HOLD at the pose it was enabled at: t_ff carries gravity, tau = S^T zeta
    g = np.zeros(4)
    c.dynamics.gravity(theta, g)
    np.testing.assert_allclose(arm.transmission.S.T @ out.motor_torque_cmd, g, atol=1e-3)
    np.testing.assert_allclose(out.joint_torque_cmd, g, atol=1e-9)
    # the state message carries the law's records as they are
    s = decode_state(StateMessage(timing, motors, c.estimated, out).assemble(0).tobytes())
    assert s["mode"] == "HOLD" and s["motor_torque_cmd"] == out.motor_torque_cmd.tolist()


def test_control_on_an_estimate_given_agrees_with_the_laws_own(arm):
    a, b = Controller(arm), Controller(arm)
    for c in (a, b):
        c.enable()
    for k in range(50):
        theta = np.array([0.1, 0.2, -0.1, 0.3]) + 1e-3 * k
        motors, timing = measured(arm, theta, np.full(4, 0.1), k * 1e-3)
        out_a = a.control(a.estimate(motors, timing))
        given = Estimate()
        given.all_rows[...] = b.estimate(motors, timing).all_rows
        out_b = b.control(given)                      # another Estimate: copied in
        np.testing.assert_array_equal(out_a.all_rows, out_b.all_rows)
        assert out_a.mode[0] == out_b.mode[0] and out_a.flags[0] == out_b.flags[0]


def test_a_fault_shows_in_the_command_and_a_missing_reply_stops_fault_damping(arm):
    c = Controller(arm)
    c.enable()
    motors, timing = measured(arm, np.zeros(4), np.array([0.5, 0, 0, 0]))
    c.fault("test")
    out = c.control(c.estimate(motors, timing))
    assert out.mode[0] == Mode.FAULT and out.flags[0] & FLAG_FAULT and out.flags[0] & FLAG_ENABLE
    assert np.abs(out.joint_torque_cmd).max() > 0             # tau = -D theta_dot
    np.testing.assert_array_equal(out.motor_velocity_cmd, 0.0)  # the motors' kd about standstill
    motors.flags[0] |= FLAG_REPLY_MISSING                     # theta_dot stale: no damping torque
    out = c.control(c.estimate(motors, timing))
    np.testing.assert_array_equal(out.joint_torque_cmd, 0.0)


def test_docs_interface_has_the_field_table():
    from pathlib import Path

    from beltarmd.control.record import field_table
    doc = (Path(__file__).resolve().parents[1] / "docs" / "interface.md").read_text()
    assert field_table() in doc and f"version {STATE_VERSION}, {STATE_DTYPE.itemsize} bytes" in doc

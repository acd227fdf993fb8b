"""The tick record and Controller.step(inp, out): the measured state in, everything decided out, nothing
else; the record's bytes are the state message."""
import numpy as np

from beltarmd.control.controller import Controller
from beltarmd.control.operating_modes import Mode
from beltarmd.control.record import (COMMAND_ROWS, FLAG_ENABLE, FLAG_FAULT, FLAG_REPLY_MISSING, OUTPUT_ROWS,
                                     TICK_DTYPE, TickRecord)
from beltarmd.io.zenoh_interface import decode_state


def measured(arm, theta, theta_dot=np.zeros(4), t_s=0.0) -> TickRecord:
    rec = TickRecord()
    S = arm.transmission.S
    rec.motor_angle[:] = S @ theta
    rec.motor_velocity[:] = S @ theta_dot
    rec.time_s[0], rec.stamp_ns[0] = t_s, int(1e9 + t_s * 1e9)
    rec.motor_fresh[:] = 1
    return rec


def test_views_write_the_record_and_rows_are_one_block():
    rec = TickRecord()
    rec.motor_kd[:] = [1.0, 2.0, 3.0, 4.0]
    rec.reference_joint_angle[2] = 0.5
    rec.flags[0] = 9
    back = np.frombuffer(rec.tobytes(), TICK_DTYPE)[0]
    assert back["motor_kd"].tolist() == [1.0, 2.0, 3.0, 4.0] and back["reference_joint_angle"][2] == 0.5
    assert back["flags"] == 9
    assert np.shares_memory(rec.outputs, rec.buffer) and rec.outputs.shape == (len(OUTPUT_ROWS), 4)
    np.testing.assert_array_equal(rec.command[COMMAND_ROWS.index("motor_kd")], [1.0, 2.0, 3.0, 4.0])


def test_step_reads_inp_and_writes_out_only(arm):
    c = Controller(arm)
    theta = np.array([0.2, -0.1, 0.3, 0.05])
    inp, out = measured(arm, theta), TickRecord()
    before = inp.tobytes()
    c.step(inp, out)                                  # DISABLED: joint state out, motors off, command zero
    assert inp.tobytes() == before                    # the input is not written
    np.testing.assert_allclose(out.joint_angle, theta, atol=1e-12)
    assert out.mode[0] == Mode.DISABLED and not out.flags[0] & FLAG_ENABLE
    assert not out.command.any()
    c.enable()
    inp.time_s[0] = 1e-3
    c.step(inp, out)
    assert out.mode[0] == Mode.HOLD and out.flags[0] & FLAG_ENABLE
    # the full MIT command, built in the controller: kp = control.motor_stiffness_Nm_rad about p_des = the
    # motor angle predicted at the command's time (at rest: the measured one), kd = the motors' damping
    # about v_des = S theta_dot_ref (= 0 holding), t_ff = the filtered motor torques
    np.testing.assert_allclose(out.motor_angle_cmd, inp.motor_angle, atol=1e-12)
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
    # the state message is these bytes
    s = decode_state(out.tobytes())
    assert s["mode"] == "HOLD" and s["motor_torque_cmd"] == out.motor_torque_cmd.tolist()


def test_two_controllers_on_the_same_records_agree_and_inp_may_be_out(arm):
    a, b = Controller(arm), Controller(arm)
    for c in (a, b):
        c.enable()
    shared = TickRecord()
    for k in range(50):
        theta = np.array([0.1, 0.2, -0.1, 0.3]) + 1e-3 * k
        inp = measured(arm, theta, np.full(4, 0.1), k * 1e-3)
        out = TickRecord()
        a.step(inp, out)
        shared.buffer[...] = inp.buffer
        b.step(shared, shared)                        # the loop's way: one record in and out
        np.testing.assert_array_equal(out.outputs, shared.outputs)
        assert out.mode[0] == shared.mode[0] and out.flags[0] & 0x23 == shared.flags[0] & 0x23


def test_a_fault_shows_in_the_record_and_a_missing_reply_stops_fault_damping(arm):
    c = Controller(arm)
    c.enable()
    inp = measured(arm, np.zeros(4), np.array([0.5, 0, 0, 0]))
    c.fault("test")
    c.step(inp, inp)
    assert inp.mode[0] == Mode.FAULT and inp.flags[0] & FLAG_FAULT and inp.flags[0] & FLAG_ENABLE
    assert np.abs(inp.joint_torque_cmd).max() > 0             # tau = -D theta_dot
    np.testing.assert_array_equal(inp.motor_velocity_cmd, 0.0)  # the motors' kd about standstill
    inp.flags[0] |= FLAG_REPLY_MISSING                        # theta_dot stale: no damping torque
    c.step(inp, inp)
    np.testing.assert_array_equal(inp.joint_torque_cmd, 0.0)

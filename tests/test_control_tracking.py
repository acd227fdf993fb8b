"""TRACKING: the law u = u_ff + K (x_ref - x) in the trajectory's space, the model correction, and the
checks a trajectory must pass before it is run."""
import numpy as np
import pytest

from beltarmd.control.controller import Controller
from beltarmd.control.record import Estimate, MotorState, Timing
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.control.tracking import JointStateEstimator, TrajectoryTracker, feedforward_correction
from beltarmd.model.arm import load_arm
from beltarmd.planning.library import Trajectory


def make_trajectory(arm, n=20, space="actuation", seed=0):
    rng = np.random.default_rng(seed)
    q = np.linspace([0.0, 0.0, 0.0, 0.0], [0.1, -0.1, 0.2, 0.05], n + 1)
    v = np.gradient(q, 1e-3, axis=0)
    tau = rng.normal(size=(n, 4))
    return Trajectory(time=np.arange(n + 1) * 1e-3, joint_angle=q, joint_velocity=v, joint_torque=tau,
                      motor_torque=arm.transmission.motor_torques(tau), feedback_gain=rng.normal(size=(n, 4, 8)),
                      gain_space=space, meta={"description_hash": arm.config.description_hash})


@pytest.mark.parametrize("space", ["actuation", "joint"])
def test_law_in_the_trajectory_space(arm, space):
    traj = make_trajectory(arm, space=space)
    tracker = TrajectoryTracker(traj, arm.transmission)
    theta, theta_dot = np.array([0.01, 0.0, -0.01, 0.0]), np.array([0.0, 0.1, 0.0, 0.0])
    estimate = Estimate()
    estimate.joint_angle_pred[:], estimate.joint_velocity[:] = theta, theta_dot     # about the predicted state
    tau = np.zeros(4)
    assert not tracker.torque(5.4e-3, MotorState(), estimate, np.zeros(4), tau)     # interval 5
    dx = traj.state[5] - np.concatenate([theta, theta_dot])
    u = traj.feedforward[5] + traj.feedback_gain[5] @ dx
    expected = arm.transmission.joint_torques(u) if space == "actuation" else u
    np.testing.assert_allclose(tau, expected, atol=1e-12)
    assert tracker.torque(traj.duration_s + 1e-3, MotorState(), estimate, np.zeros(4), tau)   # over


def test_joint_space_gain_override_uses_joint_feedforward(arm):
    traj = make_trajectory(arm, space="actuation")
    pd = np.hstack([np.diag([1.0, 2, 3, 4]), np.diag([0.1, 0.2, 0.3, 0.4])])
    tracker = TrajectoryTracker(traj, arm.transmission, feedback_gain=pd)
    tau, estimate = np.zeros(4), Estimate()
    estimate.joint_angle_pred[:], estimate.joint_velocity[:] = traj.joint_angle[0] - 0.01, traj.joint_velocity[0]
    tracker.torque(0.0, MotorState(), estimate, np.zeros(4), tau)
    np.testing.assert_allclose(tau, traj.joint_torque[0] + pd @ np.r_[np.full(4, 0.01), np.zeros(4)], atol=1e-9)


def test_correction_vanishes_for_the_same_model_without_rotors(arm):
    traj = make_trajectory(arm)
    zero = feedforward_correction(traj, arm.model, arm.model, arm.transmission, np.zeros(4), np.zeros(4))
    np.testing.assert_allclose(zero, 0.0, atol=1e-12)
    planned = load_arm(arm.config, ee_inertia_scale=10.0).model
    corr = feedforward_correction(traj, arm.model, planned, arm.transmission, np.zeros(4), np.zeros(4))
    assert np.abs(corr).max() > 0                      # the planner's heavier end effector


def test_deflection_compensation_removes_the_belt_stretch(arm):
    est = JointStateEstimator(arm.transmission, arm.K_mu, deflection_compensation=True)
    theta_true, zeta = np.array([0.2, -0.3, 0.4, 0.1]), np.array([3.0, -2.0, 1.0, 0.5])
    mu = arm.transmission.motor_angles(theta_true) + zeta / arm.K_mu   # the motors run ahead by the stretch
    theta, theta_dot = np.zeros(4), np.zeros(4)
    est.update(mu, np.zeros(4), zeta, theta, theta_dot)
    np.testing.assert_allclose(theta, theta_true, atol=1e-12)


def test_run_refusals_name_the_problem(arm):
    c = Controller(arm)
    supervisor = GoalSupervisor(c)
    c.control(c.estimate(MotorState(), Timing()))     # the arm at rest at 0
    c.enable()
    traj = make_trajectory(arm)
    traj.joint_angle[10, 1] = 3.5
    assert "leaves joint 2's limits" in supervisor.handle("run", {"trajectory": traj})["reason"]
    fast = make_trajectory(arm)
    v_max = arm.config.motor_types[arm.config.motors[1].type].v_range[1]
    fast.joint_velocity[3, 1] = v_max / 4.5 + 5.0      # motor 2 = theta_1 + 4.5 theta_2: beyond its range
    assert "beyond its protocol range" in supervisor.handle("run", {"trajectory": fast})["reason"]
    coarse = make_trajectory(arm)
    coarse.time = coarse.time * 2
    assert "differs from the loop period" in supervisor.handle("run", {"trajectory": coarse})["reason"]
    assert "feedback must be one of" in supervisor.handle("run", {"trajectory": make_trajectory(arm), "feedback": "x"})["reason"]
    moving_start = make_trajectory(arm)              # starts at 5 rad/s: faster than the approach may go
    assert "target velocity 5.000 rad/s exceeds" in supervisor.handle("run", {"trajectory": moving_start})["reason"]
    assert c.mode.name == "HOLD" and supervisor.goal is None

"""iLQR on the paper's task: goal reached in both spaces, gains that stabilise, torque limits held exactly."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from beltarmd.errors import BeltarmError
from beltarmd.planning.dynamics import ArmDynamics
from beltarmd.planning.ilqr import MotorBoxQP
from beltarmd.planning.integrator import rollout
from beltarmd.planning.problem import PAPER_TASK, Task, plan


@pytest.fixture(scope="module")
def planning_arm(config):
    from beltarmd.model.arm import load_arm
    return load_arm(config, ee_inertia_scale=config.robot.ee_inertia_scale)


@pytest.fixture(scope="module")
def paper_plans(planning_arm):
    return {space: plan(planning_arm, PAPER_TASK, space) for space in ("joint", "actuation")}


@pytest.mark.parametrize("space", ["joint", "actuation"])
def test_reaches_the_paper_goal(paper_plans, planning_arm, space):
    traj, result = paper_plans[space]
    assert result.converged and result.iterations < 200
    assert np.abs(traj.state[-1] - PAPER_TASK.x_goal).max() <= 1e-3
    np.testing.assert_allclose(traj.state[0], PAPER_TASK.x0, atol=0)
    # the stored trajectory is the dynamics' own: replaying its feed-forward reproduces it
    dyn = ArmDynamics(planning_arm, space)
    xs, _ = rollout(dyn, PAPER_TASK.x0, traj.feedforward, PAPER_TASK.dt)
    np.testing.assert_allclose(xs, traj.state, atol=1e-9)
    np.testing.assert_allclose(traj.motor_torque, planning_arm.transmission.motor_torques(traj.joint_torque),
                               atol=1e-9)
    assert traj.meta["space"] == space and traj.gain_space == space
    assert traj.meta["description_hash"] == planning_arm.config.description_hash


@pytest.mark.parametrize("space", ["joint", "actuation"])
def test_feedback_gains_reject_a_start_error(paper_plans, planning_arm, space):
    traj, _ = paper_plans[space]
    dyn = ArmDynamics(planning_arm, space)
    x0 = PAPER_TASK.x0 + np.array([0.03, -0.03, 0.03, 0.03, 0, 0, 0, 0])
    open_loop, _ = rollout(dyn, x0, traj.feedforward, PAPER_TASK.dt)
    # file convention u = u_ff + K (x_ref - x), i.e. gain -K on (x - x_ref)
    closed_loop, _ = rollout(dyn, x0, traj.feedforward, PAPER_TASK.dt, -traj.feedback_gain, traj.state)
    err_open = np.abs(open_loop[-1] - PAPER_TASK.x_goal).max()
    err_closed = np.abs(closed_loop[-1] - PAPER_TASK.x_goal).max()
    assert err_closed < 2e-3 and err_open > 0.1


@pytest.mark.parametrize("space", ["joint", "actuation"])
def test_torque_limits_hold_exactly_on_a_fast_task(planning_arm, space):
    task = Task(tf=0.5, dt=0.005)
    free, _ = plan(planning_arm, task, space, torque_limits=False)
    limited, result = plan(planning_arm, task, space, torque_limits=True)
    limit = planning_arm.torque_limits_Nm
    assert np.abs(free.motor_torque).max() > 1.2 * limit.max()       # the task does need the limits
    assert (np.abs(limited.motor_torque) <= limit).all()
    assert np.isclose(np.abs(limited.motor_torque).max(), limit.max())  # and uses them
    assert result.converged
    assert np.abs(limited.state[-1] - task.x_goal).max() <= 1e-2
    assert limited.meta["torque_limits_Nm"] == limit.tolist()


def test_box_qp_matches_a_bounded_least_squares_solution():
    rng = np.random.default_rng(5)
    qp = MotorBoxQP()
    for _ in range(20):
        A = rng.normal(size=(4, 4))
        P = A @ A.T * 10 ** rng.uniform(-3, 3) + 1e-3 * np.eye(4)
        q = rng.normal(size=4) * 10 ** rng.uniform(-2, 2)
        lo, hi = -rng.uniform(0, 2, 4), rng.uniform(0, 2, 4)
        w, clamped = qp.solve(P, q, lo, hi)
        L = np.linalg.cholesky(P)
        ref = lsq_linear(L.T, -np.linalg.solve(L, q), bounds=(lo, hi), method="bvls").x
        f = lambda x: 0.5 * x @ P @ x + q @ x  # noqa: E731
        assert (w >= lo).all() and (w <= hi).all()
        assert f(w) <= f(ref) + 1e-9 * (1 + abs(f(ref)))
        np.testing.assert_allclose(w, ref, atol=1e-6)
        assert ((w[clamped] == lo[clamped]) | (w[clamped] == hi[clamped])).all()


def test_goal_outside_the_joint_range_is_a_user_error(planning_arm):
    with pytest.raises(BeltarmError, match=r"qf\[0\]"):
        plan(planning_arm, Task(qf=[4.0, 0, 0, 0]), "joint")
    with pytest.raises(BeltarmError, match="whole number"):
        Task(tf=0.8005, dt=1e-3)

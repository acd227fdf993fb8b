"""The compiled iLQR kernels against the Python reference (Pinocchio's ABA and its derivatives, the
Python rollout, RK4 derivatives, backward pass and OSQP box QP), on the paper task."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from beltarmd.planning import kernels
from beltarmd.planning.cost import QuadraticCost
from beltarmd.planning.dynamics import ArmDynamics
from beltarmd.planning.ilqr import ILQR, ArmSteps, MotorBoxQP
from beltarmd.planning.integrator import rk4_derivatives, rollout
from beltarmd.planning.problem import PAPER_TASK, initial_controls, plan

pytestmark = pytest.mark.skipif(not kernels.available(), reason="the compiled kernels are not built")


@pytest.fixture(scope="module")
def planning_arm(config):
    from beltarmd.model.arm import load_arm
    return load_arm(config, ee_inertia_scale=config.robot.ee_inertia_scale)


def test_the_arm_is_a_chain_the_kernels_handle(planning_arm, arm):
    assert kernels.chain_of(planning_arm.model) is not None and kernels.chain_of(arm.model) is not None


def test_aba_and_its_derivatives_match_pinocchio(planning_arm):
    import pinocchio as pin
    model, data = planning_arm.model, planning_arm.model.createData()
    rng = np.random.default_rng(3)
    q, v, tau = rng.uniform(-3, 3, (3, 40, 4))
    a, a_x, a_tau = kernels.aba(kernels.chain_of(model), q, v, tau, derivatives=True)
    for i in range(len(q)):
        dq, dv, dtau = (x.copy() for x in pin.computeABADerivatives(model, data, q[i], v[i], tau[i]))
        np.testing.assert_allclose(a[i], pin.aba(model, data, q[i], v[i], tau[i]), rtol=0, atol=1e-10)
        np.testing.assert_allclose(a_x[i], np.hstack([dq, dv]), rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(a_tau[i], dtau, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("space", ["actuation", "joint"])
def test_paper_task_rollout_and_derivatives_match_the_python_loops(planning_arm, space):
    """The same trajectory within 1e-9 over the paper task (N = 800): open loop from its initial controls,
    and under feedback gains about it with the torque box (clip and Q_uu-metric projection)."""
    dyn = ArmDynamics(planning_arm, space)
    task = PAPER_TASK
    steps = ArmSteps(dyn, task.dt)
    assert steps.compiled
    us0 = initial_controls(planning_arm, dyn, task)
    xs_py, us_py = rollout(dyn, task.x0, us0, task.dt)
    xs_c, us_c = steps.rollout(task.x0, us0)
    np.testing.assert_allclose(xs_c, xs_py, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(us_c, us_py)
    AB_py = rk4_derivatives(dyn, xs_py[:-1], us_py, task.dt)
    np.testing.assert_allclose(steps.derivatives(xs_py[:-1], us_py), AB_py, rtol=1e-9, atol=1e-9)

    # closed loop under gains that push the controls out of a tight box (clipped in motor space)
    cost = QuadraticCost.paper(space, task.x_goal, task.dt)
    limit = np.full(4, 2.5)
    solver = ILQR(dyn, cost, task.dt, limit)
    F, L = solver._stage_models(xs_py, us_py)
    G, Hs = solver.backward(F, L, xs_py[-1], us_py, 0.0, compiled=False)
    K = G[:, :, :8]
    u_ff = us_py + G[:, :, 8]
    xs_py, us_py = rollout(dyn, task.x0, u_ff, task.dt, K, xs_c, limit)
    xs_c2, us_c2 = steps.rollout(task.x0, u_ff, K, xs_c, limit)
    assert (np.abs(dyn.motor_torques(us_py)) >= limit - 1e-12).any()
    np.testing.assert_allclose(xs_c2, xs_py, rtol=0, atol=1e-9)
    np.testing.assert_allclose(us_c2, us_py, rtol=0, atol=1e-9)
    # and projected in the metric of Q_uu (OSQP in Python, the exact active set compiled)
    xs_p, us_p = solver.rollout(task.x0, u_ff, K, xs_c, Hs)
    steps.chain, saved = None, steps.chain
    xs_pp, us_pp = solver.rollout(task.x0, u_ff, K, xs_c, Hs)
    steps.chain = saved
    np.testing.assert_allclose(xs_p, xs_pp, rtol=0, atol=1e-7)
    np.testing.assert_allclose(us_p, us_pp, rtol=0, atol=1e-6)


@pytest.mark.parametrize("space", ["actuation", "joint"])
def test_backward_pass_matches_the_python_loop(planning_arm, space):
    dyn = ArmDynamics(planning_arm, space)
    task = PAPER_TASK
    us0 = initial_controls(planning_arm, dyn, task)
    xs, us = rollout(dyn, task.x0, us0, task.dt)
    cost = QuadraticCost.paper(space, task.x_goal, task.dt)
    for limit, reg in ((None, 0.0), (np.full(4, 2.0), 1e-3)):
        solver = ILQR(dyn, cost, task.dt, limit)
        F, L = solver._stage_models(xs, us)
        G_py, H_py = solver.backward(F, L, xs[-1], us, reg, compiled=False)
        G_c, H_c = solver.backward(F, L, xs[-1], us, reg, compiled=True)
        scale = np.abs(G_py).max(axis=(0,), keepdims=True) + 1.0
        np.testing.assert_allclose(G_c / scale, G_py / scale, rtol=0, atol=1e-7)
        np.testing.assert_allclose(H_c, H_py, rtol=1e-8, atol=1e-8 * np.abs(H_py).max())


def test_box_qp_matches_osqp_and_least_squares():
    rng = np.random.default_rng(1)
    qp = MotorBoxQP()
    for _ in range(50):
        A = rng.normal(size=(6, 4))
        b = rng.normal(size=6) * 3
        lo, hi = -rng.uniform(0.1, 1.0, 4), rng.uniform(0.1, 1.0, 4)
        P, q = A.T @ A + 1e-3 * np.eye(4), -A.T @ b
        w, clamped = kernels.box_qp(P, q, lo, hi)
        w_osqp, clamped_osqp = qp.solve(P, q, lo, hi)
        ref = lsq_linear(np.vstack([A, np.sqrt(1e-3) * np.eye(4)]), np.r_[b, np.zeros(4)], bounds=(lo, hi),
                         tol=1e-12).x
        np.testing.assert_allclose(w, ref, atol=1e-6)
        np.testing.assert_allclose(w, w_osqp, atol=1e-6)
        assert (clamped == clamped_osqp).all()


@pytest.mark.parametrize("space", ["actuation", "joint"])
def test_the_paper_solve_is_the_python_solve(planning_arm, space, monkeypatch):
    """The whole solve with the kernels and with the Python loops: the same iterations and cost."""
    _, compiled = plan(planning_arm, PAPER_TASK, space)
    monkeypatch.setattr(kernels, "_LIB", None)
    _, python = plan(planning_arm, PAPER_TASK, space)
    assert compiled.iterations == python.iterations
    assert compiled.cost == pytest.approx(python.cost, rel=1e-9)
    np.testing.assert_allclose(compiled.xs, python.xs, rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def goal_planner_of(config):
    from beltarmd.planning.profiles import goal_planner
    return goal_planner(config)


def _goal_cost(planner, loss_weight: float):
    """(task, cost): the goal planner's cost of a 0.8 s goal from 0 to 0.3 rad on every joint."""
    from beltarmd.planning.problem import Task
    task = Task(np.zeros(4), np.full(4, 0.3), 0.8, planner.knot_s)
    return task, planner._cost(task, loss_weight)


@pytest.mark.parametrize("loss_weight", [0.0, 10.0])
def test_the_goal_cost_is_the_python_cost(goal_planner_of, loss_weight):
    """The goal planner's cost (braking loss, joint-range penalty) compiled: J and every stage matrix as
    the Python terms give them, inside and outside the joint ranges, braking and driving."""
    from dataclasses import replace
    planner = goal_planner_of
    task, cost = _goal_cost(planner, loss_weight)
    assert cost.compiled and cost._limits
    rng = np.random.default_rng(5)
    xs = rng.normal(0.0, 2.0, (task.n_intervals + 1, 8))
    xs[::3, :4] = 1.5 * planner.upper                       # beyond the range's upper end at every third knot
    us = rng.normal(0.0, 3.0, (task.n_intervals, 4))
    reference = replace(cost, compiled=False)
    J, L = cost.total(xs, us), cost.stage_matrices(xs, us)
    assert J == pytest.approx(reference.total(xs, us), rel=1e-13)
    np.testing.assert_allclose(L, reference.stage_matrices(xs, us), rtol=1e-12, atol=1e-12 * np.abs(L).max())
    assert np.abs(L[:, :12, :12] - np.swapaxes(L[:, :12, :12], 1, 2)).max() == 0.0


def test_the_goal_cost_refuses_sizes_it_would_read_past(goal_planner_of):
    from dataclasses import replace
    _, cost = _goal_cost(goal_planner_of, 10.0)
    xs, us = np.zeros((51, 8)), np.zeros((50, 4))
    with pytest.raises(ValueError, match=r"S \(3, 4\)"):
        replace(cost, S=cost.S[:3]).total(xs, us)
    with pytest.raises(ValueError, match="xs"):
        cost.total(xs[:, :6], us)


def test_the_goal_cost_falls_back_to_python_where_the_kernels_are_off(goal_planner_of, monkeypatch):
    """The benches' --python-kernels (and a build without the extension): the same J by the Python terms."""
    _, cost = _goal_cost(goal_planner_of, 10.0)
    rng = np.random.default_rng(2)
    xs, us = rng.normal(size=(51, 8)), rng.normal(size=(50, 4))
    compiled = cost.total(xs, us)
    monkeypatch.setattr(kernels, "_LIB", None)
    assert cost.total(xs, us) == pytest.approx(compiled, rel=1e-13)
    assert cost.stage_matrices(xs, us).shape == (50, 13, 13)

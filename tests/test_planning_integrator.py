"""RK4 step and its exact derivatives, and the ABA wrapper, against independent computations."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from beltarmd.planning.dynamics import ArmDynamics
from beltarmd.planning.integrator import rk4_derivatives, rk4_step, rollout


@pytest.fixture(scope="module")
def planning_arm(config):
    from beltarmd.model.arm import load_arm
    return load_arm(config, ee_inertia_scale=config.robot.ee_inertia_scale)


def central_difference(dyn, x, u, h, eps=1e-6):
    z = np.concatenate([x, u])
    J = np.empty((8, 12))
    for i in range(12):
        dz = np.zeros(12)
        dz[i] = eps
        zp, zm = z + dz, z - dz
        J[:, i] = (rk4_step(dyn, zp[:8], zp[8:], h) - rk4_step(dyn, zm[:8], zm[8:], h)) / (2 * eps)
    return J


@pytest.mark.parametrize("space", ["joint", "actuation"])
def test_rk4_derivatives_match_finite_differences(planning_arm, space):
    dyn = ArmDynamics(planning_arm, space)
    rng = np.random.default_rng(3)
    xs = np.concatenate([rng.uniform(-3, 3, (5, 4)), rng.uniform(-5, 5, (5, 4))], axis=1)
    us = rng.uniform(-6, 6, (5, 4))
    for h in (1e-3, 2e-2):   # a large step makes the stage terms of the chain rule matter
        AB = rk4_derivatives(dyn, xs, us, h)
        for k in range(len(xs)):
            J = central_difference(dyn, xs[k], us[k], h)
            np.testing.assert_allclose(AB[k], J, atol=1e-7 * max(1.0, np.abs(J).max()))
        # the stage terms matter: a single explicit-Euler Jacobian would be measurably different
        a_x = np.array([np.hstack(pin.computeABADerivatives(dyn.model, dyn.data, x[:4], x[4:],
                                                            dyn.joint_torques(u))[:2]) for x, u in zip(xs, us)])
        euler_A = np.eye(8) + h * np.concatenate([np.tile(np.hstack([np.zeros((4, 4)), np.eye(4)]), (5, 1, 1)),
                                                  a_x], axis=1)
        assert np.abs(AB[:, :, :8] - euler_A).max() > 1e3 * 1e-7


def test_rk4_step_is_fourth_order(planning_arm):
    dyn = ArmDynamics(planning_arm, "joint")
    x = np.array([0.3, 1.0, -0.5, 0.2, 1.0, -2.0, 0.5, 3.0])
    u = np.array([1.0, -2.0, 0.5, 0.1])
    ref = x
    for _ in range(64):
        ref = rk4_step(dyn, ref, u, 0.1 / 64)
    e1 = np.abs(rk4_step(dyn, rk4_step(dyn, x, u, 0.05), u, 0.05) - ref).max()
    x2 = x
    for _ in range(4):
        x2 = rk4_step(dyn, x2, u, 0.025)
    e2 = np.abs(x2 - ref).max()
    assert 8 < e1 / e2 < 40   # halving h cuts the error ~16x


@pytest.mark.parametrize("space", ["joint", "actuation"])
def test_rollout_matches_steps_and_clips_motor_torques(planning_arm, space):
    dyn = ArmDynamics(planning_arm, space)
    rng = np.random.default_rng(0)
    x0 = np.concatenate([rng.uniform(-1, 1, 4), np.zeros(4)])
    u = rng.uniform(-20, 20, (10, 4))
    xs, us = rollout(dyn, x0, u, 1e-3)
    x = x0
    for k in range(10):
        x = rk4_step(dyn, x, u[k], 1e-3)
        np.testing.assert_allclose(xs[k + 1], x, rtol=0, atol=1e-12)
    limit = np.full(4, 6.0)
    _, us_clipped = rollout(dyn, x0, u, 1e-3, motor_limit=limit)
    zeta = dyn.motor_torques(us_clipped)
    assert np.abs(zeta).max() <= 6.0 + 1e-12
    assert np.isclose(np.abs(zeta).max(), 6.0)        # the test input does exceed the limit
    assert np.abs(dyn.motor_torques(u)).max() > 6.0


def test_actuation_space_control_is_motor_torque(planning_arm):
    joint, actuation = ArmDynamics(planning_arm, "joint"), ArmDynamics(planning_arm, "actuation")
    zeta = np.array([1.0, -2.0, 0.5, 3.0])
    tau = planning_arm.transmission.joint_torques(zeta)
    x = np.array([0.1, 0.2, 0.3, 0.4, 0.0, 1.0, 0.0, -1.0])
    np.testing.assert_allclose(rk4_step(actuation, x, zeta, 1e-3), rk4_step(joint, x, tau, 1e-3), atol=1e-14)
    np.testing.assert_allclose(joint.motor_torques(tau), zeta, atol=1e-12)

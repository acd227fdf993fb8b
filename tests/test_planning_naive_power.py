"""The naive bang-bang baseline against Pinocchio's inverse dynamics; the power analysis on known answers."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from beltarmd.planning.naive import bang_bang
from beltarmd.planning.power import plot_power, power_analysis


@pytest.fixture(scope="module")
def planning_arm(config):
    from beltarmd.model.arm import load_arm
    return load_arm(config, ee_inertia_scale=config.robot.ee_inertia_scale)


def test_bang_bang_reaches_the_goal_at_rest_and_torques_are_inverse_dynamics(planning_arm):
    q0, qf, tf, dt = np.array([0, 0.6 * np.pi, 0, 0]), np.array([-np.pi, -np.pi / 2, -np.pi / 2, 0]), 0.8, 1e-3
    naive = bang_bang(planning_arm.model, q0, qf, tf, dt)
    assert naive.joint_torque.shape == (800, 4) and naive.joint_angle.shape == (801, 4)
    np.testing.assert_allclose(naive.joint_angle[[0, -1]], [q0, qf], atol=1e-12)
    np.testing.assert_allclose(naive.joint_velocity[[0, -1]], 0.0, atol=1e-12)
    a_c = 4 * (qf - q0) / tf**2
    np.testing.assert_allclose(naive.joint_acceleration[:400], np.tile(a_c, (400, 1)))
    np.testing.assert_allclose(naive.joint_acceleration[400:], np.tile(-a_c, (400, 1)))
    np.testing.assert_allclose(naive.joint_velocity[400], a_c * tf / 2)            # peak at half time
    np.testing.assert_allclose(naive.joint_angle[400], (q0 + qf) / 2, atol=1e-12)
    # tau = M(q) a + C(q, v) v + g(q), assembled from CRBA and the nonlinear effects, not RNEA itself
    data = planning_arm.model.createData()
    for k in (0, 200, 399, 400, 799):
        q, v, a = naive.joint_angle[k], naive.joint_velocity[k], naive.joint_acceleration[k]
        M = pin.crba(planning_arm.model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        tau = M @ a + pin.nonLinearEffects(planning_arm.model, data, q, v)
        np.testing.assert_allclose(naive.joint_torque[k], tau, atol=1e-9)


def test_power_known_answers(planning_arm):
    T = planning_arm.transmission
    np.testing.assert_allclose(T.S_T, [[6, 1, 1, 1], [0, 4.5, 1, 1], [0, 0, 1, 1], [0, 0, 1, -1]], atol=1e-12)
    dt, n = 0.01, 100                       # 1 s
    t = np.arange(n + 1) * dt
    # joint 4 rolls at +1 rad/s for 0.5 s, then -1 rad/s, while joint 3 holds 1 Nm (tau_4 = 0):
    # no joint does work, but motors 3 and 4 (zeta_3 = zeta_4 = 1/2, mu_dot = +-[0, 0, 1, -1]) pass
    # power to each other: +-1/2 W each, 1/2 J lost per second.
    v = np.zeros((n + 1, 4))
    v[:, 3] = np.where(t < 0.5, 1.0, -1.0)
    tau = np.tile([0.0, 0.0, 1.0, 0.0], (n, 1))
    a = power_analysis(T, t, v, tau)
    assert a.joint.peak_W == 0.0 and a.joint.loss_J == 0.0
    assert a.motor.peak_W == pytest.approx(0.5)
    assert a.motor.loss_J == pytest.approx(0.5)
    np.testing.assert_allclose(a.motor.power_W.sum(axis=1), a.joint.power_W.sum(axis=1), atol=1e-12)
    # joint 1 with 2 Nm: +2 W for 0.3 s, then -2 W for 0.7 s -> peak 2 W, loss 1.4 J in both spaces
    v = np.zeros((n + 1, 4))
    v[:, 0] = np.where(t < 0.3 - 1e-9, 1.0, -1.0)
    tau = np.tile([2.0, 0.0, 0.0, 0.0], (n, 1))
    a = power_analysis(T, t, v, tau)
    assert (a.joint.peak_W, a.joint.loss_J) == pytest.approx((2.0, 1.4))
    assert (a.motor.peak_W, a.motor.loss_J) == pytest.approx((2.0, 1.4))


def test_power_plot(tmp_path, planning_arm):
    naive = bang_bang(planning_arm.model, [0, 0, 0, 0], [1, 1, 1, 0], 0.4, 1e-3)
    a = power_analysis(planning_arm.transmission, naive.time, naive.joint_velocity, naive.joint_torque)
    png = tmp_path / "p.png"
    plot_power({"naive": a, "again": a}, png)
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000

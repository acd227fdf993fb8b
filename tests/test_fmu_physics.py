"""The plant FMU against the Python model: modal frequencies, energy, the rigid limit, statics under
gravity, the initial state, torque saturation and the brakes (motors_locked, joint_blocked_i)."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

from beltarmd.plant import ensure_fmu
from beltarmd.plant.runner import PlantFMU
from beltarmd.plant.validation import free_vibration, pose_parameters, undamped_parameters

POSES = [[0.0, 0.0, 0.0, 0.0], [0.3, 0.8, -0.6, 0.4], [1.5, -1.2, 1.0, -2.0], [-2.5, 2.0, -1.8, 0.7]]


@pytest.fixture(scope="module")
def fmu(config):
    return ensure_fmu(config)


@pytest.mark.parametrize("pose", POSES)
def test_free_vibration_matches_the_modal_analysis(fmu, arm, pose):
    result = free_vibration(fmu, arm, pose, seconds=2.0)
    assert np.all(np.abs(result.relative_error) < 0.02), (result.measured_hz, result.expected_hz)


def test_energy_is_conserved_without_losses_and_decreases_with_them(fmu):
    start = {**pose_parameters([1.0, 0.5, -0.5, 0.3], [0.5, -1.0, 1.0, 2.0])}
    with PlantFMU(fmu, {**undamped_parameters(), **start}) as plant:
        e0 = plant.get(["total_energy"])[0]
        energy = []
        for _ in range(1000):  # 10 s
            plant.step(0.01)
            energy.append(plant.get(["total_energy"])[0])
        swing = np.ptp(plant.state()[:4])  # the arm really moved
    assert np.max(np.abs(np.array(energy) - e0)) / abs(e0) < 1e-6
    assert swing > 0.5
    with PlantFMU(fmu, start) as plant:  # the config's belt damping and motor friction
        e0 = plant.get(["total_energy"])[0]
        plant.step(1.0)
        assert plant.get(["total_energy"])[0] < e0 - 1e-3


def test_belts_are_relaxed_at_the_start(fmu, arm):
    theta0, theta_dot0 = np.array([0.4, -0.7, 1.1, 0.2]), np.array([0.3, 0.1, -0.2, 0.5])
    with PlantFMU(fmu, pose_parameters(theta0, theta_dot0)) as plant:
        x = plant.state()
        beta = plant.get([f"belt_torque_{i}" for i in range(1, 5)])
    S = arm.transmission.S
    np.testing.assert_allclose(x[:4], theta0)
    np.testing.assert_allclose(x[8:12], S @ theta0, atol=1e-14)
    np.testing.assert_allclose(x[12:], S @ theta_dot0, atol=1e-14)
    np.testing.assert_allclose(beta, 0.0, atol=1e-12)


def _rigid_reference(arm, theta0, zeta_of_t, rotor_inertia, t_eval, t_breaks):
    """Pinocchio's rigid dynamics with the motors' inertia reflected through S:
    (M(theta) + S^T J S) theta_ddot = S^T zeta - rnea(theta, theta_dot, 0)."""
    model, data = arm.model, arm.model.createData()
    S = arm.transmission.S
    J_reflected = S.T @ np.diag(rotor_inertia) @ S

    def f(t, x):
        q, v = x[:4], x[4:]
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T + J_reflected
        bias = pin.rnea(model, data, q, v, np.zeros(4))
        return np.concatenate([v, np.linalg.solve(M, S.T @ zeta_of_t(t) - bias)])

    x, out = np.concatenate([theta0, np.zeros(4)]), []
    for a, b in zip(t_breaks[:-1], t_breaks[1:]):  # integrate piecewise: the pulse is discontinuous
        seg = t_eval[(t_eval >= a) & (t_eval <= b)]
        sol = solve_ivp(f, (a, b), x, t_eval=seg, rtol=1e-10, atol=1e-12, method="DOP853")
        out.append(sol.y.T if not out else sol.y.T[1:])
        x = sol.y[:, -1]
    return np.concatenate(out)


def test_stiff_belts_follow_the_rigid_dynamics(fmu, arm, config):
    theta0 = np.array([0.3, -0.4, 0.5, 0.0])
    pulse = np.array([0.6, 0.4, 0.15, 0.08])  # Nm for 50 ms, then nothing
    dt, steps, t_pulse = 1e-3, 300, 0.05
    rotor = np.array([m.rotor_inertia_kgm2 for m in config.motors])
    t = np.arange(steps + 1) * dt
    reference = _rigid_reference(arm, theta0, lambda s: pulse if s < t_pulse - 1e-12 else np.zeros(4), rotor,
                                 t, [0.0, t_pulse, t[-1]])[:, :4]

    def run(stiffness_scale):
        params = {**undamped_parameters(), **pose_parameters(theta0), "belt_damping_ratio": 0.05,
                  **{f"belt_stiffness_{i + 1}": stiffness_scale * k for i, k in enumerate(arm.K_mu)}}
        theta = [theta0]
        with PlantFMU(fmu, params) as plant:
            for k in range(steps):
                plant.set_motor_torques(pulse if k * dt < t_pulse - 1e-12 else np.zeros(4))
                plant.step(dt)
                theta.append(plant.joint_angles())
        return np.array(theta)

    motion = np.abs(reference - theta0).max()
    stiff_error = np.abs(run(1000.0) - reference).max()
    compliant_error = np.abs(run(1.0) - reference).max()
    assert motion > 0.05
    assert stiff_error < 1e-6 * motion
    assert compliant_error > 10 * stiff_error  # the belts do matter at their real stiffness


def test_gravity_is_held_by_the_belts_in_static_equilibrium(fmu, arm):
    theta0 = np.array([0.8, -0.5, 0.6, 0.3])
    with PlantFMU(fmu, {**pose_parameters(theta0), "motors_locked": True, "belt_damping_ratio": 0.7}) as plant:
        plant.step(3.0)
        x = plant.state()
        beta = plant.get([f"belt_torque_{i}" for i in range(1, 5)])
    theta = x[:4]
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), theta)
    assert np.abs(x[4:8]).max() < 1e-6
    np.testing.assert_allclose(arm.transmission.S.T @ beta, g, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(x[8:12], arm.transmission.S @ theta0, atol=1e-12)  # brakes held the motors
    assert np.abs(theta - theta0).max() > 1e-3  # the belts stretched


def test_motor_torque_saturates_at_the_limit(fmu):
    def final(torque, limit=None):
        params = {} if limit is None else {f"motor_torque_limit_{i}": limit for i in range(1, 5)}
        with PlantFMU(fmu, params) as plant:
            plant.set_motor_torques(torque)
            for _ in range(50):
                plant.step(1e-3)
            return plant.state()

    np.testing.assert_array_equal(final([100.0, -100.0, 100.0, -100.0]), final([6.0, -6.0, 6.0, -6.0]))
    np.testing.assert_array_equal(final([3.0, 0, 0, 0], limit=1.0), final([1.0, 0, 0, 0]))
    assert not np.array_equal(final([3.0, 0, 0, 0]), final([1.0, 0, 0, 0]))


def test_blocked_joint_is_held_and_can_be_blocked_while_running(fmu):
    start = pose_parameters([0.5, 0.4, -0.3, 0.2], [0.0, 1.0, 0.5, 1.0])
    with PlantFMU(fmu, {**start, "joint_blocked_2": True}) as plant:
        for _ in range(200):
            plant.step(1e-3)
        x = plant.state()
    assert x[1] == 0.4 and x[5] == 0.0
    assert abs(x[0] - 0.5) > 1e-3 and abs(x[2] + 0.3) > 1e-3

    with PlantFMU(fmu, start) as plant:
        plant.step(0.1)
        held = plant.joint_angles()[1]
        assert abs(held - 0.4) > 1e-3
        plant.set({"joint_blocked_2": True})
        for _ in range(100):
            plant.step(1e-3)
        assert plant.joint_angles()[1] == held and plant.state()[5] == 0.0
        plant.set({"joint_blocked_2": False})
        plant.set_motor_torques([0.0, 1.0, 0.0, 0.0])
        plant.step(0.05)
        assert plant.joint_angles()[1] != held


def test_joint_friction_dissipates(fmu):
    start = {**undamped_parameters(), **pose_parameters([1.0, 0.0, 0.0, 0.0])}

    def energy_loss(friction):
        with PlantFMU(fmu, {**start, **friction}) as plant:
            e0 = plant.get(["total_energy"])[0]
            plant.step(1.0)
            return e0 - plant.get(["total_energy"])[0]

    assert abs(energy_loss({})) < 1e-6
    assert energy_loss({f"joint_viscous_friction_{i}": 0.05 for i in range(1, 5)}) > 0.01
    assert energy_loss({f"joint_coulomb_friction_{i}": 0.05 for i in range(1, 5)}) > 0.01

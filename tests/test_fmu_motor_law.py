"""The plant FMU's motor law: zeta = t_ff + kp (p_des - mu) + kd (v_des - mu_dot), saturated, evaluated in
every RK4 stage: the same motion as the law held over many short steps from outside, stable for the
stiffest gains the protocol allows, bad gains refused."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.plant import ensure_fmu
from beltarmd.plant.runner import PlantError, PlantFMU

N = 4
POSE = [0.3, 0.5, -0.4, 0.2]


def _names(prefix):
    return [f"{prefix}_{i + 1}" for i in range(N)]


@pytest.fixture(scope="module")
def fmu(config):
    return ensure_fmu(config)


def _start(pose=POSE):
    return {f"initial_joint_angle_{i + 1}": q for i, q in enumerate(pose)}


def test_law_inside_matches_the_law_held_over_short_steps_outside(fmu, config):
    """Hold the pose's motor angles with the daemon's kind of gains (kp, kd, a t_ff) for 0.5 s: the FMU's
    law against zero-order holds of 20 us applied as torques (the old simulator's way)."""
    kp, kd, t_ff = np.array([8.0, 6.0, 2.0, 1.0]), np.array([0.2, 0.2, 0.2, 0.2]), np.array([0.3, -0.2, 0.1, 0.0])
    with PlantFMU(fmu, _start()) as inside, PlantFMU(fmu, _start()) as outside:
        mu0 = inside.get(_names("motor_angle"))
        p_des = mu0 + np.array([0.05, -0.04, 0.03, 0.1])      # a step in every motor's set-point
        inside.set({**dict(zip(_names("motor_stiffness"), kp)), **dict(zip(_names("motor_damping"), kd)),
                    **dict(zip(_names("motor_position_setpoint"), p_des)), **dict(zip(_names("motor_torque"), t_ff))})
        limit = np.array([m.torque_limit_Nm for m in config.motors])
        applied_outside = []
        for _ in range(500):                                  # 0.5 s in 1 ms steps
            inside.step(1e-3)
            zeta_mean = np.zeros(N)
            for _ in range(50):
                mu, mu_dot = outside.get(_names("motor_angle")), outside.get(_names("motor_velocity"))
                zeta = np.clip(t_ff + kp * (p_des - mu) + kd * (0.0 - mu_dot), -limit, limit)
                outside.set_motor_torques(zeta)
                outside.step(2e-5)
                zeta_mean += zeta / 50
            applied_outside.append(zeta_mean)
        x_in, x_out = inside.state(), outside.state()       # (theta, theta_dot, mu, mu_dot)
        np.testing.assert_allclose(x_in[:4], x_out[:4], atol=2e-5)          # rad
        np.testing.assert_allclose(x_in[8:12], x_out[8:12], atol=5e-5)      # rad
        np.testing.assert_allclose(x_in[4:8], x_out[4:8], atol=5e-4)        # rad/s, of up to 2.3 rad/s
        np.testing.assert_allclose(x_in[12:], x_out[12:], atol=5e-4)
        np.testing.assert_allclose(inside.get(_names("motor_torque_applied")), applied_outside[-1], atol=2e-3)
        moved = np.abs(inside.get(_names("motor_angle")) - mu0)
    assert np.all(moved > 1e-3), moved                         # the law really drove every motor


def test_saturation_and_no_gains_is_the_torque_input(fmu, config):
    limit = config.motors[0].torque_limit_Nm
    with PlantFMU(fmu, _start()) as plant:
        plant.set({"motor_torque_1": 100.0, "motor_torque_2": 0.5})
        plant.step(1e-3)
        applied = plant.get(_names("motor_torque_applied"))
    np.testing.assert_allclose(applied, [limit, 0.5, 0.0, 0.0], atol=1e-12)


def test_the_stiffest_protocol_gains_stay_stable(fmu, config):
    """kd = 5 Nm s/rad (the MIT range's top) on a 1.2e-4 kg m^2 rotor: kd/J = 42 000 1/s; one RK4 step of
    1 ms would diverge, the FMU shortens its sub-step for the gains."""
    kd_max = config.motor_types["beltarm-6nm"].kd_range[1]
    with PlantFMU(fmu, _start()) as plant:
        mu0 = plant.get(_names("motor_angle"))
        plant.set({**dict(zip(_names("motor_damping"), [kd_max] * N)), **dict(zip(_names("motor_stiffness"), [50.0] * N)),
                   **dict(zip(_names("motor_position_setpoint"), mu0 + 0.02))})
        for _ in range(200):
            plant.step(1e-3)
        substeps = plant.get(["substeps"])[0]
        mu = plant.get(_names("motor_angle"))
    J = config.motors[0].rotor_inertia_kgm2
    assert substeps >= kd_max / J * 1e-3 / 2.5                  # short enough for RK4 at kd/J
    assert np.all(np.isfinite(mu)) and np.all(np.abs(mu - mu0) < 0.05)


@pytest.mark.parametrize("name,value", [("motor_stiffness_2", -1.0), ("motor_damping_3", float("nan"))])
def test_bad_gains_are_refused_with_their_name(fmu, name, value):
    with PlantFMU(fmu, _start()) as plant:
        before = plant.state()
        with pytest.raises(PlantError, match=name):     # at fmi2SetReal (NaN) or at the step (negative)
            plant.set({name: value})
            plant.step(1e-3)
        np.testing.assert_array_equal(plant.state(), before)   # nothing was stepped
        plant.set({name: 0.0})
        plant.step(1e-3)                                # a good value again: it steps on

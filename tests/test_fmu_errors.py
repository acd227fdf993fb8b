"""Bad parameters and inputs give an FMI error status and a logged message, never a crash or NaN outputs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from beltarmd.plant import ensure_fmu
from beltarmd.plant.runner import PlantError, PlantFMU

FMI2_ERROR = 3
OUTPUTS = [f"joint_angle_{i}" for i in range(1, 5)] + [f"belt_torque_{i}" for i in range(1, 5)] + ["total_energy"]


@pytest.fixture(scope="module")
def fmu(config):
    return ensure_fmu(config)


@pytest.mark.parametrize("name, value, message", [
    ("belt_stiffness_2", -1.0, r"belt_stiffness_2 = -1: expected a finite value > 0 Nm/rad"),
    ("rotor_inertia_3", -1e-4, r"rotor_inertia_3 = -0\.0001: expected a finite value > 0 kg m\^2"),
    ("rotor_inertia_1", 0.0, r"rotor_inertia_1 = 0: expected"),
    ("payload_mass", -0.5, r"payload_mass = -0\.5: expected a finite value >= 0 kg"),
    ("belt_damping_ratio", -0.1, r"belt_damping_ratio = -0\.1"),
    ("internal_step", 0.0, r"internal_step = 0: expected a finite value > 0 s"),
    ("motor_torque_limit_4", -6.0, r"motor_torque_limit_4 = -6"),
])
def test_bad_parameter_fails_initialisation_with_a_message(fmu, name, value, message):
    with pytest.raises(PlantError, match=message) as info:
        PlantFMU(fmu, {name: value})
    assert info.value.status == FMI2_ERROR
    assert "fmi2ExitInitializationMode" in str(info.value)


def test_nan_parameter_is_refused_when_set(fmu):
    with pytest.raises(PlantError, match=r"gravity = nan: expected a finite value") as info:
        PlantFMU(fmu, {"gravity": math.nan})
    assert info.value.status == FMI2_ERROR


def test_nan_input_is_refused_and_the_outputs_stay_finite(fmu):
    with PlantFMU(fmu, {"initial_joint_angle_1": 0.3}) as plant:
        plant.set_motor_torques([0.5, 0.0, 0.0, 0.0])
        plant.step(0.01)
        before = plant.get(OUTPUTS)
        with pytest.raises(PlantError, match=r"fmi2SetReal: motor_torque_2 = nan: expected a finite value") as info:
            plant.set_motor_torques([0.5, math.nan, 0.0, 0.0])
        assert info.value.status == FMI2_ERROR
        assert any("motor_torque_2 = nan" in text for _, text in plant.messages)
        np.testing.assert_array_equal(plant.get(OUTPUTS), before)
        plant.step(0.01)  # the refused value was not taken: it goes on with the last good input
        after = plant.get(OUTPUTS)
        assert np.all(np.isfinite(after)) and not np.array_equal(after, before)
        with pytest.raises(PlantError, match="motor_torque_1 = inf"):
            plant.set_motor_torques([math.inf, 0.0, 0.0, 0.0])


def test_a_diverging_step_is_refused_and_the_state_kept(fmu):
    with PlantFMU(fmu, {"gravity": 1e300, "initial_joint_angle_1": 1.0}) as plant:
        before = plant.get(OUTPUTS)
        with pytest.raises(PlantError, match=r"fmi2DoStep: the state became non-finite") as info:
            plant.step(0.01)
        assert info.value.status == FMI2_ERROR
        after = plant.get(OUTPUTS)
    np.testing.assert_array_equal(after, before)
    assert np.all(np.isfinite(after))


def test_fixed_parameters_cannot_change_while_stepping(fmu):
    with PlantFMU(fmu) as plant:
        plant.step(0.01)
        with pytest.raises(PlantError, match="belt_stiffness_1 cannot be set now"):
            plant.set({"belt_stiffness_1": 100.0})
        with pytest.raises(PlantError, match="joint_angle_1 cannot be set now"):
            plant.set({"joint_angle_1": 1.0})
        plant.set({"motor_torque_limit_1": 2.0, "motors_locked": True})  # tunable ones can
        plant.step(0.01)


def test_unknown_value_reference_and_bad_step_size_are_errors(fmu):
    with PlantFMU(fmu) as plant:
        with pytest.raises(PlantError, match="no Real variable with value reference 9999"):
            plant._call(plant.fmu.getReal, [9999])
        with pytest.raises(PlantError, match="communicationStepSize = -0.001"):
            plant.step(-1e-3)
        with pytest.raises(PlantError, match="no Integer variables"):
            plant._call(plant.fmu.getInteger, [0])

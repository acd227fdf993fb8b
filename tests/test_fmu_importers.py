"""Two independent importers run the plant FMU: fmpy (its low-level FMU2Slave and simulate_fmu) and
libcosim (the FMI Library based co-simulation engine, through libcosimpy); they agree."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Slave

from beltarmd.plant import ensure_fmu
from beltarmd.plant.runner import PlantFMU

THETA0 = [0.5, -0.3, 0.2, 0.1]
TORQUE = [0.4, -0.2, 0.1, 0.05]
STEPS, DT = 200, 1e-3


@pytest.fixture(scope="module")
def fmu(config):
    return ensure_fmu(config)


@pytest.fixture(scope="module")
def reference(fmu):
    """joint angles after STEPS steps of DT under TORQUE from THETA0, through beltarmd's wrapper."""
    with PlantFMU(fmu, {f"initial_joint_angle_{i + 1}": a for i, a in enumerate(THETA0)}) as plant:
        plant.set_motor_torques(TORQUE)
        for _ in range(STEPS):
            plant.step(DT)
        return plant.joint_angles()


def test_fmpy_low_level_fmu2slave(fmu, reference):
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    directory = extract(str(fmu))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=directory, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="raw")
    try:
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.setReal([vr[f"initial_joint_angle_{i}"] for i in range(1, 5)], THETA0)
        slave.exitInitializationMode()
        torque_refs = [vr[f"motor_torque_{i}"] for i in range(1, 5)]
        angle_refs = [vr[f"joint_angle_{i}"] for i in range(1, 5)]
        t = 0.0
        for _ in range(STEPS):
            slave.setReal(torque_refs, TORQUE)
            slave.doStep(currentCommunicationPoint=t, communicationStepSize=DT)
            t += DT
        theta = np.array(slave.getReal(angle_refs))
        slave.terminate()
    finally:
        slave.freeInstance()
        shutil.rmtree(directory, ignore_errors=True)
    np.testing.assert_array_equal(theta, reference)
    assert np.abs(theta - THETA0).max() > 1e-2


def test_fmpy_simulate_fmu(fmu, reference):
    inputs = np.array([(0.0, *TORQUE), (1.0, *TORQUE)],
                      dtype=[("time", float)] + [(f"motor_torque_{i}", float) for i in range(1, 5)])
    result = simulate_fmu(str(fmu), stop_time=STEPS * DT, output_interval=DT, input=inputs,
                          start_values={f"initial_joint_angle_{i + 1}": a for i, a in enumerate(THETA0)},
                          output=[f"joint_angle_{i}" for i in range(1, 5)])
    theta = np.array([result[f"joint_angle_{i}"][-1] for i in range(1, 5)])
    np.testing.assert_allclose(theta, reference, atol=1e-12)


def test_libcosim_runs_it(fmu, reference):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    execution = CosimExecution.from_step_size(step_size=int(DT * 1e9))  # ns
    index = execution.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(fmu), instance_name="plant"))
    refs = {v.name.decode(): v.reference for v in execution.slave_variables(index)}
    for i in range(4):
        assert execution.real_initial_value(index, refs[f"initial_joint_angle_{i + 1}"], THETA0[i])
        assert execution.real_initial_value(index, refs[f"motor_torque_{i + 1}"], TORQUE[i])
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer=observer)
    assert execution.simulate_until(target_time=int(STEPS * DT * 1e9))
    theta = np.array(observer.last_real_values(index, [refs[f"joint_angle_{i}"] for i in range(1, 5)]))
    np.testing.assert_allclose(theta, reference, atol=1e-12)


def test_wrong_guid_is_refused_with_a_message(fmu):
    md = read_model_description(str(fmu))
    directory = extract(str(fmu))
    messages = []
    from ctypes import byref

    from fmpy import calloc, free
    from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                           fmi2CallbackLoggerTYPE)
    from fmpy.logging import addLoggerProxy

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, category, msg: messages.append(msg.decode()))
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(callbacks))
    slave = FMU2Slave(guid="{00000000-0000-0000-0000-000000000000}", unzipDirectory=directory,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="wrong")
    try:
        with pytest.raises(Exception, match="Failed to instantiate"):
            slave.instantiate(callbacks=callbacks)
    finally:
        slave.freeLibrary()
        shutil.rmtree(directory, ignore_errors=True)
    assert any("does not match" in m and md.guid in m for m in messages)


def test_reset_and_fmu_state_roll_back_exactly(fmu):
    params = {"initial_joint_angle_2": 0.4}
    with PlantFMU(fmu, params) as plant:
        plant.set_motor_torques(TORQUE)
        plant.step(0.05)
        saved = plant.fmu.getFMUstate()
        plant.step(0.05)
        ahead = plant.state()
        plant.fmu.setFMUstate(saved)
        plant.step(0.05)
        np.testing.assert_array_equal(plant.state(), ahead)
        plant.fmu.freeFMUstate(saved)

        plant.fmu.reset()  # back to the start values: initialise again as a fresh instance
        plant.fmu.setupExperiment(startTime=0.0)
        plant.fmu.enterInitializationMode()
        plant.set(params)
        plant.fmu.exitInitializationMode()
        plant.time = 0.0
        plant.set_motor_torques(TORQUE)
        plant.step(0.05)
        restarted = plant.state()
    with PlantFMU(fmu, params) as fresh:
        fresh.set_motor_torques(TORQUE)
        fresh.step(0.05)
        np.testing.assert_array_equal(restarted, fresh.state())

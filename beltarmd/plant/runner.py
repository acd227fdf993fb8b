"""Step the plant FMU from Python through fmpy's low-level FMU2Slave, by variable name.

    with PlantFMU(path, parameters={"motors_locked": True, "gravity": 0.0}) as plant:
        plant.set_motor_torques([0.1, 0, 0, 0])
        plant.step(1e-3)
        theta = plant.joint_angles()
"""
from __future__ import annotations

import shutil
from ctypes import byref
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy import calloc, free
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.logging import addLoggerProxy

from ..errors import BeltarmError

from ..joints import N_JOINTS


def _names(prefix: str) -> list[str]:
    return [f"{prefix}_{i + 1}" for i in range(N_JOINTS)]


class PlantError(BeltarmError):
    """An FMI call of the plant failed; the message is what the FMU logged, ``status`` the FMI status."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class PlantFMU:
    """One instance of the plant FMU, initialised with ``parameters`` (name -> value; Booleans as bool).

    What the FMU logs is kept in ``messages`` ((status, text) pairs); a failing FMI call raises
    :class:`PlantError` with the FMU's own message.
    """

    def __init__(self, path: str | Path, parameters: dict | None = None, instance_name: str = "plant"):
        self.path = Path(path)
        if not self.path.is_file():
            raise BeltarmError(f"{self.path}: no such FMU (build one with `beltarm fmu build`)")
        try:
            self.description = read_model_description(str(self.path))
        except Exception as exc:  # fmpy raises plain Exceptions for bad archives and XML
            raise BeltarmError(f"{self.path}: not a readable FMU ({exc})") from None
        if self.description.coSimulation is None:
            raise BeltarmError(f"{self.path}: not a Co-Simulation FMU")
        self.variables = {v.name: v for v in self.description.modelVariables}
        self.messages: list[tuple[int, str]] = []
        self._dir = extract(str(self.path))
        self.fmu = FMU2Slave(guid=self.description.guid, unzipDirectory=self._dir,
                             modelIdentifier=self.description.coSimulation.modelIdentifier,
                             instanceName=instance_name)
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(self._callbacks))
        self._open = False
        self.time = 0.0
        self._torque_refs = self.refs(_names("motor_torque"))
        self._state_refs = self.refs(_names("joint_angle") + _names("joint_velocity") + _names("motor_angle")
                                     + _names("motor_velocity"))
        try:
            self._call(self.fmu.instantiate, callbacks=self._callbacks)
            self._open = True
            self._call(self.fmu.setupExperiment, startTime=0.0)
            self._call(self.fmu.enterInitializationMode)
            self.set(parameters or {})
            self._call(self.fmu.exitInitializationMode)
        except Exception:
            self.close()
            raise

    def _log(self, environment, instance_name, status, category, message):
        self.messages.append((status, message.decode(errors="replace")))

    def _call(self, function, *args, **kwargs):
        seen = len(self.messages)
        try:
            return function(*args, **kwargs)
        except Exception as exc:  # fmpy raises FMICallException (or Exception from instantiate)
            logged = "; ".join(text for _, text in self.messages[seen:]) or str(exc)
            raise PlantError(f"{self.path.name}: {logged}", getattr(exc, "status", None)) from None

    # ------------------------------------------------------------------ variables by name
    def refs(self, names: list[str]) -> list[int]:
        unknown = [n for n in names if n not in self.variables]
        if unknown:
            raise BeltarmError(f"{self.path}: no variable(s) {unknown} in the FMU")
        return [self.variables[n].valueReference for n in names]

    def set(self, values: dict) -> None:
        reals = {k: float(v) for k, v in values.items() if self._type(k) == "Real"}
        bools = {k: bool(v) for k, v in values.items() if self._type(k) == "Boolean"}
        if reals:
            self._call(self.fmu.setReal, self.refs(list(reals)), list(reals.values()))
        if bools:
            self._call(self.fmu.setBoolean, self.refs(list(bools)), list(bools.values()))

    def get(self, names: list[str]) -> np.ndarray:
        return np.array(self._call(self.fmu.getReal, self.refs(names)))

    def _type(self, name: str) -> str:
        if name not in self.variables:
            raise BeltarmError(f"{self.path}: no variable {name!r} in the FMU")
        return self.variables[name].type

    # ------------------------------------------------------------------ stepping
    def set_motor_torques(self, zeta) -> None:
        self._call(self.fmu.setReal, self._torque_refs, [float(z) for z in zeta])

    def step(self, dt: float) -> None:
        self._call(self.fmu.doStep, currentCommunicationPoint=self.time, communicationStepSize=dt)
        self.time += dt

    def state(self) -> np.ndarray:
        """(theta, theta_dot, mu, mu_dot), 16 values (rad, rad/s)."""
        return np.array(self._call(self.fmu.getReal, self._state_refs))

    def joint_angles(self) -> np.ndarray:
        return self.state()[:N_JOINTS]

    # ------------------------------------------------------------------ life cycle
    def close(self) -> None:
        if self._open:
            try:
                self.fmu.terminate()
            except Exception:
                pass
            self.fmu.freeInstance()  # also unloads the library
            self._open = False
            self.fmu.dll = None
        elif self.fmu.dll is not None:
            self.fmu.freeLibrary()
            self.fmu.dll = None
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

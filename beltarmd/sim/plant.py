"""The simulator's plant: the FMU stepped once per control period, with preallocated I/O buffers.

:class:`beltarmd.plant.runner.PlantFMU` instantiates and initialises the FMU (by variable name); this
adapter then calls fmpy's low-level ``fmi2SetReal`` / ``fmi2DoStep`` / ``fmi2GetReal`` on ctypes arrays
allocated once, so a step allocates nothing and (ctypes releasing the GIL during the C call) lets the
controller's thread run meanwhile. Outputs are numpy views on the FMU's output buffer, refreshed by
``step``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from fmpy.fmi2 import fmi2Real, fmi2True, fmi2ValueReference

from ..plant.runner import PlantFMU

from ..joints import N_JOINTS
OUTPUTS = ("motor_angle", "motor_velocity", "joint_angle", "joint_velocity", "belt_torque", "motor_torque_applied")
LAW_INPUTS = ("motor_torque", "motor_position_setpoint", "motor_velocity_setpoint", "motor_stiffness", "motor_damping")


def _names(prefix: str) -> list[str]:
    return [f"{prefix}_{i + 1}" for i in range(N_JOINTS)]


class FmuPlant:
    """The plant FMU behind the simulated motors.

    ``law`` (a (5, 4) view on the input buffer): each motor's impedance law for the next ``step``, rows
    t_ff (Nm), p_des (rad, plant motor angle), v_des (rad/s), kp (Nm/rad), kd (Nm s/rad); all zero: no torque.
    Attributes after each ``step`` (views, shape (4,)): ``motor_angle`` (rad), ``motor_velocity`` (rad/s),
    ``joint_angle`` (rad), ``joint_velocity`` (rad/s), ``belt_torque`` (Nm), ``motor_torque_applied`` (Nm,
    mean over the step); ``substeps`` (shape (1,): RK4 sub-steps of the step); ``time`` (s).
    """

    def __init__(self, fmu_path: str | Path, initial_joint_angles=None, parameters: dict | None = None):
        q0 = np.zeros(N_JOINTS) if initial_joint_angles is None else np.asarray(initial_joint_angles, float)
        params = {f"initial_joint_angle_{i + 1}": float(q0[i]) for i in range(N_JOINTS)}
        params.update(parameters or {})
        self._plant = PlantFMU(fmu_path, parameters=params, instance_name="beltarm-sim")
        fmu = self._plant.fmu
        self._component = fmu.component
        self._set_real, self._get_real, self._do_step = fmu.fmi2SetReal, fmu.fmi2GetReal, fmu.fmi2DoStep
        in_refs = self._plant.refs([n for prefix in LAW_INPUTS for n in _names(prefix)])
        out_refs = self._plant.refs([n for prefix in OUTPUTS for n in _names(prefix)] + ["substeps"])
        self._in_vr = (fmi2ValueReference * len(in_refs))(*in_refs)
        self._in = (fmi2Real * len(in_refs))()
        self._n_in = len(in_refs)
        self.law = np.ctypeslib.as_array(self._in).reshape(len(LAW_INPUTS), N_JOINTS)
        self._out_vr = (fmi2ValueReference * len(out_refs))(*out_refs)
        self._out = (fmi2Real * len(out_refs))()
        self._n_out = len(out_refs)
        out = np.ctypeslib.as_array(self._out)
        for k, name in enumerate(OUTPUTS):
            setattr(self, name, out[k * N_JOINTS:(k + 1) * N_JOINTS])
        self.substeps = out[len(OUTPUTS) * N_JOINTS:]
        self._blocked_refs = self._plant.refs(_names("joint_blocked"))
        self.time = 0.0
        self._get_real(self._component, self._out_vr, self._n_out, self._out)

    def step(self, dt: float) -> None:
        """Advance ``dt`` seconds with the motors' laws in ``law`` (the FMU saturates at the torque limits)."""
        self._set_real(self._component, self._in_vr, self._n_in, self._in)
        self._do_step(self._component, self.time, dt, fmi2True)
        self.time += dt
        self._get_real(self._component, self._out_vr, self._n_out, self._out)

    def set_joint_blocked(self, joint: int | None) -> None:
        """Fault: hold joint ``joint`` (0-based) at its angle (FMU parameters joint_blocked_i); None frees all."""
        flags = [joint == i for i in range(N_JOINTS)]
        self._plant.fmu.setBoolean(self._blocked_refs, flags)

    def close(self) -> None:
        self._plant.close()


def fmu_path_for(config, fmu_path=None) -> Path:
    """The FMU to run: ``fmu_path``, else ``sim.fmu`` of the config (relative to it), else a build of this
    config (``beltarmd.plant.ensure_fmu``)."""
    if fmu_path is not None:
        return Path(fmu_path)
    if config.sim.fmu:
        return (config.path.parent / config.sim.fmu).resolve()
    from ..plant import ensure_fmu
    return ensure_fmu(config)


__all__ = ["FmuPlant", "fmu_path_for"]

"""Checks of the plant FMU against the Python model, shared by the tests and tools/bench_fmu.py.

``free_vibration`` excites the locked-motor arm (gravity 0, no damping) with a small joint velocity and
returns the frequencies of its modal coordinates (FFT peaks) next to sqrt(eig(K_theta, M(theta_0))).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..model.arm import Arm
from ..model.vibration_modes import generalized_modes
from .runner import PlantFMU

from ..joints import N_JOINTS


def undamped_parameters() -> dict:
    """Plant parameters with every loss off (belt damping, motor and joint friction, the damped joint stops:
    moved out of reach)."""
    params = {"belt_damping_ratio": 0.0}
    for i in range(1, N_JOINTS + 1):
        params[f"joint_stop_lower_{i}"] = -1e3
        params[f"joint_stop_upper_{i}"] = 1e3
        params[f"motor_viscous_friction_{i}"] = 0.0
        params[f"joint_viscous_friction_{i}"] = 0.0
        params[f"joint_coulomb_friction_{i}"] = 0.0
    return params


def pose_parameters(theta, theta_dot=None) -> dict:
    theta_dot = np.zeros(N_JOINTS) if theta_dot is None else theta_dot
    params = {f"initial_joint_angle_{i + 1}": float(theta[i]) for i in range(N_JOINTS)}
    params.update({f"initial_joint_velocity_{i + 1}": float(theta_dot[i]) for i in range(N_JOINTS)})
    return params


@dataclass
class FreeVibration:
    pose: np.ndarray          # rad
    measured_hz: np.ndarray   # (4,) FFT peak of each modal coordinate
    expected_hz: np.ndarray   # (4,) sqrt(eig(K_theta, M(pose))) / 2 pi

    @property
    def relative_error(self) -> np.ndarray:
        return self.measured_hz / self.expected_hz - 1.0


def free_vibration(fmu_path, arm: Arm, pose, seconds: float = 2.0, dt: float = 1e-3,
                   velocity_rad_s: float = 0.01, extra_parameters: dict | None = None) -> FreeVibration:
    """Free vibration about ``pose`` with the motors locked, gravity 0 and no damping.

    The joint angles are projected on the modes v_k of (K_theta - w^2 M(pose)) v = 0; each modal
    coordinate's spectrum (Hann window, zero-padded to a 0.01 Hz grid, parabolic peak interpolation)
    gives its frequency.
    """
    pose = np.asarray(pose, dtype=float)
    params = {**undamped_parameters(), "motors_locked": True, "gravity": 0.0,
              **pose_parameters(pose, np.full(N_JOINTS, velocity_rad_s)), **(extra_parameters or {})}
    steps = int(round(seconds / dt))
    theta = np.empty((steps, N_JOINTS))
    with PlantFMU(fmu_path, params) as plant:
        for k in range(steps):
            plant.step(dt)
            theta[k] = plant.joint_angles()
    M = pin.crba(arm.model, arm.model.createData(), pose)
    M = np.triu(M) + np.triu(M, 1).T
    omega, V = generalized_modes(arm.joint_stiffness, M[None])
    modal = np.linalg.solve(V[0], (theta - pose).T).T
    n_fft = 1 << int(np.ceil(np.log2(100.0 / dt)))  # 0.01 Hz bins
    freqs = np.fft.rfftfreq(n_fft, dt)
    window = np.hanning(steps)
    measured = np.empty(N_JOINTS)
    for k in range(N_JOINTS):
        spectrum = np.abs(np.fft.rfft((modal[:, k] - modal[:, k].mean()) * window, n_fft))
        i = int(np.argmax(spectrum[1:-1])) + 1
        a, b, c = spectrum[i - 1:i + 2]
        shift = 0.5 * (a - c) / (a - 2 * b + c)
        measured[k] = freqs[i] + shift * (freqs[1] - freqs[0])
    return FreeVibration(pose, measured, omega[0] / (2 * np.pi))

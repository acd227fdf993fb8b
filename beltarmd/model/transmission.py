"""Transmission between joint space and actuation space (paper §III, eq. 1, 4-6).

mu = S theta (angles and velocities), tau = S^T zeta (torques). All maps accept one vector or a
trajectory of shape (..., 4): the last axis is the joint/motor index.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError


def gear_ratios_from_teeth(teeth: dict) -> np.ndarray:
    """The paper's g (eq. 5) for this arm's topology, from the teeth numbers of the gear stages.

    g1 = N_1^5 N_5^6, g2 = N_2^7 N_7^8, g3 = N_3^9, g4 = N_4^10, g5 = N_3^9 N_9^11, g6 = N_4^10 N_10^12,
    with N_b^a = n_a / n_b on the wheel sides the belt runs on.
    """
    need = ["n1", "n2", "n3", "n4", "n5_in", "n5_out", "n6", "n7_in", "n7_out", "n8",
            "n9_in", "n9_out", "n10_in", "n10_out", "n11", "n12"]
    missing = [k for k in need if k not in teeth]
    if missing:
        raise ConfigError(f"transmission.teeth: missing {missing} (eq. 5 needs all of {need})")
    t = teeth
    return np.array([
        (t["n1"] / t["n5_in"]) * (t["n5_out"] / t["n6"]),
        (t["n2"] / t["n7_in"]) * (t["n7_out"] / t["n8"]),
        t["n3"] / t["n9_in"],
        t["n4"] / t["n10_in"],
        (t["n3"] / t["n9_in"]) * (t["n9_out"] / t["n11"]),
        (t["n4"] / t["n10_in"]) * (t["n10_out"] / t["n12"]),
    ])


def structure_matrix_from_gear_ratios(g) -> np.ndarray:
    """S (mu = S theta) from eq. (4): S^T = [[1/g1, 1, 1, 1], [0, 1/g2, 1/g3, 1/g4],
    [0, 0, 1/g5, 1/g6], [0, 0, 1/g5, -1/g6]]."""
    g = np.asarray(g, dtype=float)
    S_T = np.array([
        [1 / g[0], 1.0, 1.0, 1.0],
        [0.0, 1 / g[1], 1 / g[2], 1 / g[3]],
        [0.0, 0.0, 1 / g[4], 1 / g[5]],
        [0.0, 0.0, 1 / g[4], -1 / g[5]],
    ])
    return S_T.T.copy()


@dataclass(frozen=True)
class Transmission:
    """The constant linear map between joints and motors. ``structure_matrix`` is S (mu = S theta)."""

    structure_matrix: np.ndarray

    def __post_init__(self):
        S = np.asarray(self.structure_matrix, dtype=float)
        object.__setattr__(self, "structure_matrix", S)
        object.__setattr__(self, "S_inv", np.linalg.inv(S))
        object.__setattr__(self, "S_T", S.T.copy())
        object.__setattr__(self, "S_inv_T", np.linalg.inv(S).T.copy())

    @property
    def S(self) -> np.ndarray:
        return self.structure_matrix

    def motor_angles(self, joint_angles):
        """mu = S theta (rad); also motor velocities from joint velocities (rad/s)."""
        return np.asarray(joint_angles) @ self.S_T

    def joint_angles(self, motor_angles):
        """theta = S^-1 mu (rad); also joint velocities from motor velocities."""
        return np.asarray(motor_angles) @ self.S_inv_T

    def joint_torques(self, motor_torques):
        """tau = S^T zeta (Nm)."""
        return np.asarray(motor_torques) @ self.S

    def motor_torques(self, joint_torques):
        """zeta = S^-T tau (Nm): the unique motor torques that produce the joint torques."""
        return np.asarray(joint_torques) @ self.S_inv

    motor_velocities = motor_angles
    joint_velocities = joint_angles

    @property
    def condition_number(self) -> float:
        return float(np.linalg.cond(self.S))

"""Continuous rigid-body dynamics of the arm, in joint or actuation space (paper §VI-B).

The state is x = [theta, theta_dot] (rad, rad/s) in both spaces; the control u is the joint torque tau
(Nm, ``space="joint"``) or the motor torque zeta (Nm, ``space="actuation"``) with tau = S^T zeta inside
the dynamics. Accelerations and their analytical derivatives come from Pinocchio's ABA.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..model.arm import Arm

SPACES = ("joint", "actuation")


class ArmDynamics:
    """theta_ddot = ABA(theta, theta_dot, tau(u)) with tau = control_map @ u.

    ``control_map`` is I (joint space) or S^T (actuation space); ``motor_map`` gives the motor torques of
    a control, zeta = motor_map @ u: S^-T (joint space) or I (actuation space).
    """

    def __init__(self, arm: Arm, space: str = "actuation"):
        if space not in SPACES:
            raise ValueError(f"space must be one of {SPACES}, got {space!r}")
        self.arm = arm
        self.space = space
        self.model = arm.model
        self.data = arm.model.createData()
        self.nq = arm.model.nq
        self.nx = 2 * self.nq
        self.nu = self.nq
        S = arm.transmission
        if space == "joint":
            self.control_map = np.eye(self.nq)
            self.motor_map = S.S_inv_T.copy()
        else:
            self.control_map = S.S_T.copy()
            self.motor_map = np.eye(self.nq)
        self.joint_control = space == "joint"

    def joint_torques(self, u: np.ndarray) -> np.ndarray:
        """tau (Nm) of controls u (..., 4)."""
        return u if self.joint_control else u @ self.control_map.T

    def motor_torques(self, u: np.ndarray) -> np.ndarray:
        """zeta (Nm) of controls u (..., 4)."""
        return u @ self.motor_map.T

    def controls_from_joint_torques(self, tau: np.ndarray) -> np.ndarray:
        return tau if self.joint_control else self.arm.transmission.motor_torques(tau)

    def gravity_controls(self, q: np.ndarray) -> np.ndarray:
        """The control that holds the arm still at q (quasi-static)."""
        return self.controls_from_joint_torques(pin.computeGeneralizedGravity(self.model, self.data, q).copy())

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """theta_ddot (rad/s^2) for joint torques tau (Nm)."""
        return pin.aba(self.model, self.data, q, v, tau)

    def acceleration_derivatives(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray):
        """ABA and its derivatives at many points (M, 4) each.

        Returns (a (M,4), a_x (M,4,8) = [da/dq, da/dv], a_tau (M,4,4) = M^-1): one Pinocchio call per point.
        """
        m, nq = len(q), self.nq
        a = np.empty((m, nq))
        a_q = np.empty((m, nq, nq))
        a_v = np.empty((m, nq, nq))
        a_tau = np.empty((m, nq, nq))
        model, data = self.model, self.data
        derivatives = pin.computeABADerivatives
        ddq = data.ddq        # a view of Pinocchio's buffer, refreshed by every call
        for i, (qi, vi, ti) in enumerate(zip(q, v, tau)):
            a_q[i], a_v[i], a_tau[i] = derivatives(model, data, qi, vi, ti)
            a[i] = ddq
        return a, np.concatenate([a_q, a_v], axis=2), a_tau

"""Continuous dynamics of the compliant arm: the rigid links on belts driven by the motors' rotors.

The state is x = [theta, theta_dot, mu, mu_dot] (16,: rad, rad/s, rad, rad/s), the control u the motors'
feed-forward torque t_ff (Nm, the MIT command's torque field), exactly as the plant FMU has them
(fmu/model.h):

    beta        = K_mu (mu - S theta) + D_mu (mu_dot - S theta_dot)        belt torques (Nm)
    theta_ddot  = ABA(theta, theta_dot, S^T beta - b_joint theta_dot)      the rigid arm (Pinocchio)
    zeta        = u + kd (v_des - mu_dot)                                  the motors' law (MIT, kp = 0)
    mu_ddot     = (zeta - b_motor mu_dot - beta) / J_rotor

with the physical arm's model (payload, no planning inertia scale), K_mu from the belt chains, the belt
damping D_mu,i = 2 ratio sqrt(K_mu,i m_i), m_i = 1 / (S M(theta_0)^-1 S^T)_ii as the FMU derives it at its
initial pose, the rotors' inertia and viscous friction of the config's motors, and kd / v_des the
motors' own damping about the reference velocity the controller sends (control.motor_damping_Nms_rad,
v_des = S theta_dot_ref). Jacobians are analytic: one Pinocchio ABA-derivatives call per point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..model.arm import Arm
from ..joints import N_JOINTS
from ..plant.build import BELT_DAMPING_RATIO

NQ = N_JOINTS
NX = 4 * NQ          # theta, theta_dot, mu, mu_dot
NU = NQ
THETA, THETA_DOT, MU, MU_DOT = (slice(i * NQ, (i + 1) * NQ) for i in range(4))
_UPPER = np.triu(np.ones((NQ, NQ), dtype=bool))


@dataclass
class CompliantParameters:
    """What the compliant model needs beside the rigid arm (per motor, SI units)."""

    K_mu: np.ndarray                # belt stiffness, Nm/rad
    belt_damping: np.ndarray        # D_mu, Nm s/rad
    rotor_inertia: np.ndarray       # J, kg m^2
    motor_friction: np.ndarray      # b_motor, Nm s/rad
    motor_kd: np.ndarray            # the MIT law's kd, Nm s/rad
    joint_friction: np.ndarray      # b_joint, Nm s/rad (the FMU's default: 0)

    @classmethod
    def of_arm(cls, arm: Arm, q0, K_mu_scale: float = 1.0) -> "CompliantParameters":
        """The plant's parameters for ``arm`` started at q0 (the FMU derives D_mu there)."""
        motors = arm.config.motors
        K = np.asarray(arm.K_mu, float) * K_mu_scale
        S = arm.transmission.S
        data = arm.model.createData()
        M = pin.crba(arm.model, data, np.asarray(q0, float))
        M = np.triu(M) + np.triu(M, 1).T
        seen = 1.0 / np.diag(S @ np.linalg.solve(M, S.T))
        return cls(K_mu=K, belt_damping=2.0 * BELT_DAMPING_RATIO * np.sqrt(K * seen),
                   rotor_inertia=np.array([m.rotor_inertia_kgm2 for m in motors], float),
                   motor_friction=np.array([m.viscous_friction_Nms for m in motors], float),
                   motor_kd=np.asarray(arm.config.control.motor_damping_Nms_rad, float),
                   joint_friction=np.zeros(NQ))


class CompliantDynamics:
    """x_dot = f(x, u; v_des) of the module docstring and its Jacobians (f_x (16, 16), f_u (16, 4))."""

    nx, nu = NX, NU

    def __init__(self, arm: Arm, params: CompliantParameters):
        self.arm = arm
        self.model = arm.model
        self.data = arm.model.createData()
        self.p = params
        self.S = np.ascontiguousarray(arm.transmission.S)
        self.S_T = self.S.T.copy()
        self.inv_J = 1.0 / params.rotor_inertia
        self.motor_damping_total = params.belt_damping + params.motor_friction + params.motor_kd

    def belt_torques(self, x: np.ndarray) -> np.ndarray:
        """beta (Nm) at x (16,)."""
        p = self.p
        return (p.K_mu * (x[MU] - self.S @ x[THETA]) + p.belt_damping * (x[MU_DOT] - self.S @ x[THETA_DOT]))

    def joint_torques(self, x: np.ndarray) -> np.ndarray:
        return self.S_T @ self.belt_torques(x) - self.p.joint_friction * x[THETA_DOT]

    def motor_law(self, x: np.ndarray, u: np.ndarray, v_des: np.ndarray) -> np.ndarray:
        """zeta (Nm): the motors' torque under the command u with velocity setpoint v_des."""
        return u + self.p.motor_kd * (v_des - x[MU_DOT])

    def derivative(self, x: np.ndarray, u: np.ndarray, v_des: np.ndarray) -> np.ndarray:
        beta = self.belt_torques(x)
        tau = self.S_T @ beta - self.p.joint_friction * x[THETA_DOT]
        xdot = np.empty(NX)
        xdot[THETA] = x[THETA_DOT]
        xdot[THETA_DOT] = pin.aba(self.model, self.data, x[THETA], x[THETA_DOT], tau)
        xdot[MU] = x[MU_DOT]
        xdot[MU_DOT] = (self.motor_law(x, u, v_des) - self.p.motor_friction * x[MU_DOT] - beta) * self.inv_J
        return xdot

    def jacobians(self, x: np.ndarray, u: np.ndarray, v_des: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f_x (16, 16), f_u (16, 4), f_w (16, 8)) at (x, u; v_des); f_w: of the unmodelled torques w = [a
        joint torque added to the arm's (another payload, joint friction), a belt torque added to beta (a
        belt stiffer or softer than K_mu)] (Nm), the observer's."""
        p, S, S_T = self.p, self.S, self.S_T
        tau = self.joint_torques(x)
        a_q, a_v, Minv = pin.computeABADerivatives(self.model, self.data, x[THETA], x[THETA_DOT], tau)
        Minv = np.where(_UPPER, Minv, Minv.T)       # Pinocchio fills the upper triangle
        KS, DS = p.K_mu[:, None] * S, p.belt_damping[:, None] * S      # dbeta/dtheta = -KS, /dtheta_dot = -DS
        A = np.zeros((NX, NX))
        A[THETA, THETA_DOT] = np.eye(NQ)
        A[THETA_DOT, THETA] = a_q - Minv @ (S_T @ KS)
        A[THETA_DOT, THETA_DOT] = a_v - Minv @ (S_T @ DS + np.diag(p.joint_friction))
        A[THETA_DOT, MU] = Minv @ (S_T * p.K_mu)
        A[THETA_DOT, MU_DOT] = Minv @ (S_T * p.belt_damping)
        A[MU, MU_DOT] = np.eye(NQ)
        A[MU_DOT, THETA] = self.inv_J[:, None] * KS
        A[MU_DOT, THETA_DOT] = self.inv_J[:, None] * DS
        A[MU_DOT, MU] = np.diag(-p.K_mu * self.inv_J)
        A[MU_DOT, MU_DOT] = np.diag(-self.motor_damping_total * self.inv_J)
        B = np.zeros((NX, NU))
        B[MU_DOT] = np.diag(self.inv_J)
        E = np.zeros((NX, 2 * NQ))
        E[THETA_DOT, :NQ] = Minv
        E[THETA_DOT, NQ:] = Minv @ S_T
        E[MU_DOT, NQ:] = np.diag(-self.inv_J)
        return A, B, E

    def equilibrium(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, u): the arm at rest at theta, the belts stretched to carry gravity (u = zeta = beta)."""
        g = pin.computeGeneralizedGravity(self.model, self.data, np.asarray(theta, float))
        beta = np.linalg.solve(self.S_T, g)
        x = np.zeros(NX)
        x[THETA] = theta
        x[MU] = self.S @ theta + beta / self.p.K_mu
        return x, beta

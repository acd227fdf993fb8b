"""The trajectory cost with the motors' velocity ranges (and the joints' ranges): quadratic penalties beyond
soft limits.

The MIT protocol's velocity field bounds what a motor can report (``motor_types.*.v_range``): beyond it the
reply saturates and the daemon refuses the trajectory. With mu_dot = S theta_dot, the running cost gets

    l_v = 1/2 w sum_j max(0, |mu_dot_j| - v_soft_j)^2   (times dt, as the rest of the running cost)

(its Gauss-Newton Hessian w S^T diag(active) S, exact where active), so iLQR keeps every motor below
v_soft, a margin inside the protocol range; likewise 1/2 w_q sum_i max(0, theta_i - (upper_i - m),
(lower_i + m) - theta_i)^2 keeps the joints inside control.joint_*_rad by the margin m.
:func:`plan_within_velocity` is :func:`.problem.plan` with them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.arm import Arm
from .cost import QuadraticCost
from .dynamics import ArmDynamics
from .ilqr import ILQROptions
from .problem import Task, initial_controls, solve_task, to_trajectory

VELOCITY_MARGIN = 0.9     # v_soft = this fraction of the protocol range
VELOCITY_WEIGHT = 1e3     # w, per (rad/s)^2 of excess, per second
JOINT_MARGIN_RAD = 0.05   # m
JOINT_WEIGHT = 1e7        # w_q, per rad^2 of excess, per second


@dataclass
class VelocityLimitedCost(QuadraticCost):
    S: np.ndarray = None             # structure matrix (mu = S theta)
    v_soft: np.ndarray = None        # rad/s per motor
    weight: float = VELOCITY_WEIGHT
    lower: np.ndarray = None         # rad, soft joint range (the margin applied)
    upper: np.ndarray = None
    joint_weight: float = JOINT_WEIGHT

    def _excess(self, xs):
        mu_dot = xs[:, 4:] @ self.S.T
        return np.sign(mu_dot) * np.maximum(np.abs(mu_dot) - self.v_soft, 0.0)

    def _joint_excess(self, xs):
        q = xs[:, :4]
        return np.maximum(q - self.upper, 0.0) + np.minimum(q - self.lower, 0.0)

    def total(self, xs, us) -> float:
        e, eq = self._excess(xs[:-1]), self._joint_excess(xs[:-1])
        return super().total(xs, us) + 0.5 * self.dt * (self.weight * float((e * e).sum())
                                                        + self.joint_weight * float((eq * eq).sum()))

    def running_gradients(self, xs, us):
        lx, lu = super().running_gradients(xs, us)
        lx = lx.copy()
        lx[:, 4:] += self.weight * self.dt * self._excess(xs[:-1]) @ self.S
        lx[:, :4] += self.joint_weight * self.dt * self._joint_excess(xs[:-1])
        return lx, lu

    def running_hessians(self, xs, us) -> np.ndarray:
        """(N, 12, 12) over [u, x] (the backward pass's order); the penalties act on x only."""
        active = (self._excess(xs[:-1]) != 0).astype(float)            # (N, 4)
        H = np.zeros((len(us), 12, 12))
        H[:, 8:, 8:] = self.weight * self.dt * np.einsum("ji,nj,jk->nik", self.S, active, self.S)
        i = np.arange(4, 8)
        H[:, i, i] = self.joint_weight * self.dt * (self._joint_excess(xs[:-1]) != 0)
        return H

    def weights(self) -> dict:
        return {**super().weights(), "velocity_soft_limit_rad_s": self.v_soft.tolist(), "velocity_weight": self.weight,
                "joint_soft_range_rad": [self.lower.tolist(), self.upper.tolist()], "joint_weight": self.joint_weight}


def motor_velocity_ranges(arm: Arm) -> np.ndarray:
    """The largest |mu_dot| (rad/s) each motor's protocol field represents."""
    cfg = arm.config
    return np.array([min(abs(v) for v in cfg.motor_types[m.type].v_range) for m in cfg.motors])


def plan_within_velocity(arm: Arm, task: Task, torque_limit_Nm=None, margin: float = VELOCITY_MARGIN,
                         options: ILQROptions | None = None, callback=None, terminal_scale: float = 10.0):
    """Actuation-space iLQR of ``task`` with |mu_dot_j| kept below margin x the motors' velocity ranges and
    |zeta_j| <= ``torque_limit_Nm`` (default: the motors' limits); the paper's terminal weight x
    ``terminal_scale`` (a shorter, limited motion otherwise ends mrad short of the goal). Returns
    (Trajectory, ILQRResult)."""
    dyn = ArmDynamics(arm, "actuation")
    base = QuadraticCost.paper("actuation", task.x_goal, task.dt)
    cost = VelocityLimitedCost(base.x_goal, base.Q, base.R, terminal_scale * base.Qf, base.dt, S=arm.transmission.S,
                               v_soft=margin * motor_velocity_ranges(arm),
                               lower=arm.joint_lower_rad + JOINT_MARGIN_RAD, upper=arm.joint_upper_rad - JOINT_MARGIN_RAD)
    limit = arm.torque_limits_Nm if torque_limit_Nm is None else np.broadcast_to(torque_limit_Nm, (4,)).astype(float)
    result = solve_task(dyn, cost, task, initial_controls(arm, dyn, task), limit, options, callback)
    traj = to_trajectory(arm, dyn, task, cost, result, limit)
    mu_dot = traj.joint_velocity @ arm.transmission.S_T
    traj.meta["max_motor_velocity_rad_s"] = np.abs(mu_dot).max(axis=0).tolist()
    return traj, result

"""The naive baseline of the paper's case 1: bang-bang joint accelerations, torques by inverse dynamics.

Every joint accelerates with a_c = 4 (theta_f - theta_0) / t_f^2 for the first half of the motion and
decelerates with -a_c for the second, so it arrives at theta_f at rest after t_f; the joint torques are
Pinocchio's RNEA tau = M(theta) theta_ddot + h(theta, theta_dot) along that motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin


@dataclass
class NaiveTrajectory:
    time: np.ndarray             # (N+1,) s
    joint_angle: np.ndarray      # (N+1, 4) rad
    joint_velocity: np.ndarray   # (N+1, 4) rad/s
    joint_acceleration: np.ndarray  # (N, 4) rad/s^2 over each interval's start
    joint_torque: np.ndarray     # (N, 4) Nm, RNEA at the start of each interval


def bang_bang(model: pin.Model, q0, qf, tf: float, dt: float) -> NaiveTrajectory:
    """The bang-bang motion q0 -> qf in tf (s), sampled every dt (s); torques by RNEA on ``model``."""
    q0, qf = np.asarray(q0, float), np.asarray(qf, float)
    n = int(round(tf / dt))
    t = np.arange(n + 1) * dt
    a_c = 4.0 * (qf - q0) / tf**2
    first = (t <= tf / 2)[:, None]
    q = np.where(first, q0 + 0.5 * a_c * t[:, None] ** 2, qf - 0.5 * a_c * (tf - t[:, None]) ** 2)
    v = np.where(first, a_c * t[:, None], a_c * (tf - t[:, None]))
    # acceleration held over [t_k, t_k+1): +a_c while the interval starts in the first half
    a = np.where((t[:-1] + 0.5 * dt <= tf / 2)[:, None], a_c, -a_c)
    data = model.createData()
    tau = np.array([pin.rnea(model, data, q[k], v[k], a[k]) for k in range(n)])
    return NaiveTrajectory(t, q, v, a, tau)

"""The controllers of the daemon's modes, each writing desired joint torques tau (Nm) into a given array.

- :class:`JointStateEstimator`: theta = S^-1 mu, theta_dot = S^-1 mu_dot, optionally with the belt
  deflection removed, theta_hat = S^-1 (mu - K_mu^-1 zeta) (paper §IV: the belts stretch by K_mu^-1 zeta).
- :class:`GravityCompensation` and :class:`JointPD`: HOLD (g(theta) + PD at the held pose) and MOVING
  (inverse dynamics of the ruckig reference + PD), with Pinocchio's RNEA on the physical arm's model.
- :class:`TrajectoryTracker`: TRACKING, u = u_ff(t) + K(t) (x_ref(t) - x) with the iLQR gains of a
  library trajectory, in its ``gain_space`` ("joint": u = tau; "actuation": u = zeta, tau = S^T zeta).

All of them preallocate their work arrays; per tick they only write into existing buffers.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..planning.library import Trajectory


class JointStateEstimator:
    """Joint angles/velocities from motor angles/velocities (and motor torques for the deflection)."""

    def __init__(self, transmission, K_mu=None, deflection_compensation: bool = False):
        self.S_inv = np.ascontiguousarray(transmission.S_inv)
        self.compliance = None if not deflection_compensation else 1.0 / np.asarray(K_mu, dtype=float)
        self._mu = np.zeros(len(self.S_inv))

    def update(self, mu, mu_dot, zeta, theta_out, theta_dot_out) -> None:
        """mu (rad), mu_dot (rad/s), zeta (Nm, measured) -> theta_out (rad), theta_dot_out (rad/s)."""
        if self.compliance is None:
            np.dot(self.S_inv, mu, out=theta_out)
        else:
            np.multiply(self.compliance, zeta, out=self._mu)
            np.subtract(mu, self._mu, out=self._mu)
            np.dot(self.S_inv, self._mu, out=theta_out)
        np.dot(self.S_inv, mu_dot, out=theta_dot_out)


class GravityCompensation:
    """g(theta) and the inverse dynamics M(q) a + C(q, v) v + g(q) (Nm) from Pinocchio, on preallocated data."""

    def __init__(self, model: pin.Model):
        self.model = model
        self.data = model.createData()

    def gravity(self, q, out) -> None:
        out[:] = pin.computeGeneralizedGravity(self.model, self.data, q)

    def inverse_dynamics(self, q, v, a, out) -> None:
        out[:] = pin.rnea(self.model, self.data, q, v, a)


class JointPD:
    """tau += Kp (q_ref - q) + Kd (v_ref - v) (Nm), gains per joint (Nm/rad, Nms/rad)."""

    def __init__(self, kp, kd):
        self.kp = np.asarray(kp, dtype=float).copy()
        self.kd = np.asarray(kd, dtype=float).copy()
        self._e = np.zeros(len(self.kp))

    def add(self, q_ref, v_ref, q, v, tau) -> None:
        np.subtract(q_ref, q, out=self._e)
        self._e *= self.kp
        tau += self._e
        np.subtract(v_ref, v, out=self._e)
        self._e *= self.kd
        tau += self._e


class TrajectoryTracker:
    """u = u_ff[k] + K[k] (x_ref[k] - x) for the interval k that contains t, mapped to joint torques.

    ``use_feedforward`` / ``use_feedback`` switch the two terms off for baselines.
    """

    def __init__(self, trajectory: Trajectory, transmission, use_feedforward: bool = True,
                 use_feedback: bool = True):
        self.trajectory = trajectory
        self.dt_s = trajectory.dt
        self.n_intervals = trajectory.n_intervals
        self.duration_s = trajectory.duration_s
        self.actuation = trajectory.gain_space == "actuation"
        self._S_T = np.ascontiguousarray(transmission.S_T)
        self._state = np.ascontiguousarray(trajectory.state)                 # (N+1, 8)
        self._u_ff = np.ascontiguousarray(trajectory.feedforward) if use_feedforward \
            else np.zeros((self.n_intervals, 4))
        self._gain = np.ascontiguousarray(trajectory.feedback_gain) if use_feedback \
            else np.zeros_like(trajectory.feedback_gain)
        self._dx = np.zeros(8)
        self._u = np.zeros(4)
        self.index = 0

    @property
    def start_angle(self) -> np.ndarray:
        return self.trajectory.joint_angle[0]

    @property
    def start_velocity(self) -> np.ndarray:
        return self.trajectory.joint_velocity[0]

    def interval(self, t_s: float) -> int:
        """Index k of the interval holding t (s), or n_intervals once t is past the end."""
        return min(int(t_s / self.dt_s + 1e-6), self.n_intervals)

    def reference(self, k: int) -> np.ndarray:
        """x_ref[k] = [theta, theta_dot] (8,) (a view)."""
        return self._state[min(k, self.n_intervals)]

    def torque(self, t_s: float, theta, theta_dot, tau_out) -> bool:
        """Desired joint torques at t (s) since the trajectory's start into ``tau_out``; True once t is past the end."""
        k = self.interval(t_s)
        self.index = k
        if k >= self.n_intervals:
            return True
        x_ref = self._state[k]
        np.subtract(x_ref[:4], theta, out=self._dx[:4])
        np.subtract(x_ref[4:], theta_dot, out=self._dx[4:])
        np.dot(self._gain[k], self._dx, out=self._u)
        self._u += self._u_ff[k]
        if self.actuation:
            np.dot(self._S_T, self._u, out=tau_out)   # tau = S^T zeta
        else:
            tau_out[:] = self._u
        return False

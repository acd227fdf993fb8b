"""Explicit RK4 with zero-order hold (paper §VI-B) and the exact derivatives of its step.

x_{k+1} = F(x_k, u_k): the four RK4 stages of x_dot = [theta_dot, ABA(theta, theta_dot, tau(u))] with u
held over the step h (s). :func:`rk4_derivatives` differentiates F by the chain rule through the four
stages, batched over all knots of a trajectory (one Pinocchio ABA-derivatives call per stage and knot,
everything else stacked numpy).
"""
from __future__ import annotations

import numpy as np
from pinocchio import aba

from .dynamics import ArmDynamics


def rk4_step(dyn: ArmDynamics, x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    """One RK4 step of length h (s) from x (8,) under the held control u (4,)."""
    nq = dyn.nq
    q, v = x[:nq], x[nq:]
    tau = dyn.joint_torques(u)
    aba = dyn.acceleration
    a1 = aba(q, v, tau)
    v2 = v + 0.5 * h * a1
    a2 = aba(q + 0.5 * h * v, v2, tau)
    v3 = v + 0.5 * h * a2
    a3 = aba(q + 0.5 * h * v2, v3, tau)
    v4 = v + h * a3
    a4 = aba(q + h * v3, v4, tau)
    return np.concatenate([q + (h / 6.0) * (v + 2.0 * (v2 + v3) + v4),
                           v + (h / 6.0) * (a1 + 2.0 * (a2 + a3) + a4)])


def rollout(dyn: ArmDynamics, x0: np.ndarray, u_ff: np.ndarray, h: float,
            gain: np.ndarray | None = None, x_ref: np.ndarray | None = None,
            motor_limit: np.ndarray | None = None, project=None) -> tuple[np.ndarray, np.ndarray]:
    """Simulate N = len(u_ff) steps from x0 under u_k = u_ff[k] + gain[k] @ (x_k - x_ref[k]) (the
    iLQR forward pass, gain = the solver's K) or, without ``gain``, open loop u_k = u_ff[k].

    With ``motor_limit`` (4,) Nm, each control that leaves the box |motor_map u| <= motor_limit is
    replaced by ``project(k, u)`` or, without ``project``, clipped in motor space.
    Returns (xs (N+1, 8), us (N, 4)) with the controls actually applied.
    """
    n = len(u_ff)
    nq = dyn.nq
    xs = np.empty((n + 1, dyn.nx))
    us = np.empty((n, dyn.nu))
    xs[0] = x0
    model, data = dyn.model, dyn.data
    control_map = None if dyn.joint_control else dyn.control_map
    motor_map = dyn.motor_map
    motor_inv = np.linalg.inv(motor_map)
    h2, h6 = 0.5 * h, h / 6.0
    limit = motor_limit is not None
    actuation_limit = limit and not dyn.joint_control   # motor_map = I: clip u itself
    hi = None if motor_limit is None else np.asarray(motor_limit, float)
    lo = None if motor_limit is None else -hi
    if gain is None:
        gain = np.zeros((n, dyn.nu, dyn.nx))
        offset = u_ff
    else:   # u_k = offset_k + gain_k x_k: the reference part batched
        offset = u_ff - np.einsum("kij,kj->ki", gain, x_ref[:n])
    for k, (u0, K) in enumerate(zip(offset, gain)):
        x = xs[k]
        u = u0 + K @ x
        if limit:
            z = u if actuation_limit else motor_map @ u
            if (np.abs(z) > hi).any():
                u = motor_inv @ np.minimum(np.maximum(z, lo), hi) if project is None else project(k, u)
        us[k] = u
        tau = u if control_map is None else control_map @ u
        q = x[:nq]
        v = x[nq:]
        a1 = aba(model, data, q, v, tau)
        v2 = v + h2 * a1
        a2 = aba(model, data, q + h2 * v, v2, tau)
        v3 = v + h2 * a2
        a3 = aba(model, data, q + h2 * v2, v3, tau)
        v4 = v + h * a3
        a4 = aba(model, data, q + h * v3, v4, tau)
        xn = xs[k + 1]
        xn[:nq] = q + h6 * (v + v4 + 2.0 * (v2 + v3))
        xn[nq:] = v + h6 * (a1 + a4 + 2.0 * (a2 + a3))
    return xs, us


def rk4_derivatives(dyn: ArmDynamics, xs: np.ndarray, us: np.ndarray, h: float) -> np.ndarray:
    """Jacobian [A_k B_k] = dF/d[x, u] (N, 8, 12) of the RK4 step at each knot (xs (N, 8), us (N, 4)).

    Chain rule through the stages: with z = [x, u], x_1 = x, x_2 = x + h/2 k_1, x_3 = x + h/2 k_2,
    x_4 = x + h k_3 and k_s = f(x_s, u), dk_s/dz = f_x(x_s) dx_s/dz + f_u(x_s) dz_u; then
    dF/dz = [I 0] + h/6 (dk_1 + 2 dk_2 + 2 dk_3 + dk_4).
    """
    n, nx = xs.shape
    nq, nu = dyn.nq, dyn.nu
    tau = dyn.joint_torques(us)
    E = np.zeros((n, nx, nx + nu))
    E[:, :, :nx] = np.eye(nx)
    q, v = xs[:, :nq], xs[:, nq:]
    dx_s = E                              # dx_s/dz of the current stage
    q_s, v_s = q, v
    total = np.zeros_like(E)
    for stage, (c_next, weight) in enumerate(((0.5, 1.0), (0.5, 2.0), (1.0, 2.0), (None, 1.0))):
        a_s, a_x, a_tau = dyn.acceleration_derivatives(q_s, v_s, tau)
        dk = np.empty_like(E)
        dk[:, :nq] = dx_s[:, nq:]                     # d(theta_dot_s)/dz
        dk[:, nq:] = a_x @ dx_s                       # da_s/dx_s dx_s/dz
        dk[:, nq:, nx:] += a_tau if dyn.joint_control else a_tau @ dyn.control_map
        total += weight * dk
        if c_next is not None:
            q_s, v_s = q + (c_next * h) * v_s, v + (c_next * h) * a_s
            dx_s = E + (c_next * h) * dk
    return E + (h / 6.0) * total

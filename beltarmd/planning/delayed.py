"""The compliant arm in discrete time with the one-tick command delay, and its linearisation.

Timing (the MIT exchange, ``control.command_delay_ticks`` = 1): the controller's tick j measures the state
x_j at t_j and computes the command of interval j+1 ([t_{j+1}, t_{j+2}]); the command acting over interval
j is the one computed in tick j-1, the *pending* command p_j, known exactly to the controller (it sent it).
The augmented state z_j = [x_j, p_j] (20,) then evolves under the tick's decision w_j (= p_{j+1}):

    z_{j+1} = [F(x_j, p_j; v_des_j), w_j]

with F one period of the continuous dynamics (:mod:`.compliant_dynamics`) under the zero-order-held
command p_j and velocity setpoint v_des_j (RK4 with ``SUBSTEPS`` sub-steps: the rotors on the belts ring
at ~2000 rad/s, beyond what one 1 ms RK4 step resolves). The linearisation about a nominal (z_j, w_j) is
exact for the zero-order hold of the linearised continuous model: [A_d B_d E_d] from
expm([[f_x f_u f_w], [0 0 0]] h), E_d the effect of unmodelled torques held over the period (the observer's).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from .compliant_dynamics import NQ, NU, NX, CompliantDynamics

NZ = NX + NU          # augmented state: x (16) + pending command (4)
SUBSTEPS = 4          # RK4 sub-steps per period: lambda h = 0.5 for the rotors' 2000 rad/s


def step(dyn: CompliantDynamics, x: np.ndarray, u: np.ndarray, v_des: np.ndarray, h: float,
         substeps: int = SUBSTEPS) -> np.ndarray:
    """x after one period h (s) under the held command u (Nm) and motor velocity setpoint v_des (rad/s)."""
    f = dyn.derivative
    s = h / substeps
    for _ in range(substeps):
        k1 = f(x, u, v_des)
        k2 = f(x + 0.5 * s * k1, u, v_des)
        k3 = f(x + 0.5 * s * k2, u, v_des)
        k4 = f(x + s * k3, u, v_des)
        x = x + (s / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return x


def rollout(dyn: CompliantDynamics, z0: np.ndarray, w_ff: np.ndarray, v_des: np.ndarray, h: float,
            gain: np.ndarray | None = None, z_ref: np.ndarray | None = None,
            limit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Simulate len(w_ff) ticks from z0 under w_j = w_ff[j] + gain[j] (z_ref[j] - z_j) (open loop without
    ``gain``), each command clipped to |w| <= ``limit`` (Nm) when given. Returns (zs (N+1, 20), ws (N, 4))."""
    n = len(w_ff)
    zs = np.empty((n + 1, NZ))
    ws = np.empty((n, NU))
    zs[0] = z0
    for j in range(n):
        z = zs[j]
        w = w_ff[j] if gain is None else w_ff[j] + gain[j] @ (z_ref[j] - z)
        if limit is not None:
            w = np.clip(w, -limit, limit)
        ws[j] = w
        zs[j + 1, :NX] = step(dyn, z[:NX], z[NX:], v_des[j], h)
        zs[j + 1, NX:] = w
    return zs, ws


def linearise(dyn: CompliantDynamics, zs: np.ndarray, v_des: np.ndarray, h: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A (N, 20, 20), B (N, 20, 4), E (N, 16, 8)) of z_{j+1} = A_j z_j + B_j w_j (+ [E_j e_j, 0]) about the
    nominal zs (N, 20); e_j the unmodelled joint and belt torques (Nm) held over interval j
    (:meth:`CompliantDynamics.jacobians`' f_w)."""
    n = len(zs)
    M = np.zeros((n, NZ + 2 * NQ, NZ + 2 * NQ))
    for j in range(n):
        M[j, :NX, :NX], M[j, :NX, NX:NZ], M[j, :NX, NZ:] = dyn.jacobians(zs[j, :NX], zs[j, NX:], v_des[j])
    Phi = expm(M * h)                        # one batched call
    A = np.zeros((n, NZ, NZ))
    A[:, :NX] = Phi[:, :NX, :NZ]
    B = np.zeros((n, NZ, NU))
    B[:, NX:, :] = np.eye(NU)
    return A, B, np.ascontiguousarray(Phi[:, :NX, NZ:])

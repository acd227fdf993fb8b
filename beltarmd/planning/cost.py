"""Quadratic tracking cost of the trajectory problem (paper eq. 15, weights from §VI-B / docs/paper-data.md).

J = sum_k l(x_k, u_k) dt + l_f(x_N) with l = 1/2 (x - x_f)^T Q (x - x_f) + 1/2 u^T R u and
l_f = 1/2 (x_N - x_f)^T Q_f (x_N - x_f): the running cost integrated over time plus the terminal cost
(crocoddyl's convention, 1/2 included). Weights are diagonal; u is tau or zeta (Nm) by the space.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels

# The paper's weights per control space (docs/paper-data.md, "The trajectory experiment").
PAPER_WEIGHTS = {
    "joint": {"Q": [0.1] * 8, "R": [0.1, 0.1, 0.1, 500.0],
              "Qf": [6e4, 3e4, 2e4, 1e3, 1e4, 1e4, 1e4, 1e4]},
    "actuation": {"Q": [0.1] * 8, "R": [10.0] * 4,
                  "Qf": [3e5, 4e4, 3e4, 1e3, 1e4, 1e4, 1e4, 1e4]},
}


@dataclass
class QuadraticCost:
    x_goal: np.ndarray   # x_f = [theta_f, theta_dot_f] (8,)
    Q: np.ndarray        # (8,) diagonal running state weight
    R: np.ndarray        # (4,) diagonal running control weight
    Qf: np.ndarray       # (8,) diagonal terminal weight
    dt: float            # s: the running cost is l(x, u) dt
    # optional joint range (rad, (4,) each) kept by a one-sided quadratic penalty on the running states,
    # 1/2 limit_weight (theta - clip(theta, lower, upper))^2: zero inside, Gauss-Newton exact outside
    joint_lower: np.ndarray | None = None
    joint_upper: np.ndarray | None = None
    limit_weight: float = 0.0

    def __post_init__(self):
        for name in ("x_goal", "Q", "R", "Qf"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float))
        if (self.R <= 0).any() or (self.Q < 0).any() or (self.Qf < 0).any():
            raise ValueError("weights: R must be positive, Q and Qf non-negative")
        self._limits = self.limit_weight > 0 and self.joint_lower is not None and self.joint_upper is not None

    def _excess(self, xs: np.ndarray) -> np.ndarray:
        """theta - clip(theta, lower, upper) at the running knots (N, 4): 0 inside the range."""
        q = xs[:-1, :4]
        return q - np.clip(q, self.joint_lower, self.joint_upper)

    @classmethod
    def paper(cls, space: str, x_goal, dt: float) -> "QuadraticCost":
        w = PAPER_WEIGHTS[space]
        return cls(np.asarray(x_goal, float), w["Q"], w["R"], w["Qf"], dt)

    def weights(self) -> dict:
        return {"Q": self.Q.tolist(), "R": self.R.tolist(), "Qf": self.Qf.tolist()}

    def total(self, xs: np.ndarray, us: np.ndarray) -> float:
        """J of a trajectory xs (N+1, 8), us (N, 4)."""
        e = xs - self.x_goal
        running = 0.5 * self.dt * (np.einsum("ki,i,ki->", e[:-1], self.Q, e[:-1])
                                   + np.einsum("ki,i,ki->", us, self.R, us))
        if self._limits:
            running += 0.5 * self.dt * self.limit_weight * float(np.square(self._excess(xs)).sum())
        return float(running + 0.5 * e[-1] @ (self.Qf * e[-1]))

    def running_gradients(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l_x dt (N, 8), l_u dt (N, 4)) at the knots k < N."""
        lx = self.dt * (xs[:-1] - self.x_goal) * self.Q
        if self._limits:
            lx[:, :4] += self.dt * self.limit_weight * self._excess(xs)
        return lx, self.dt * us * self.R

    def running_state_curvature(self, xs: np.ndarray) -> np.ndarray:
        """Diagonal of l_xx dt (N, 8) at the knots k < N."""
        out = np.broadcast_to(self.dt * self.Q, (len(xs) - 1, len(self.Q))).copy()
        if self._limits:
            out[:, :4] += self.dt * self.limit_weight * (self._excess(xs) != 0)
        return out

    def terminal_gradient(self, x_n: np.ndarray) -> np.ndarray:
        return self.Qf * (x_n - self.x_goal)

    def stage_matrices(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """L (N, nz, nz) over [du, dx, 1] (nz = nu + nx + 1, :class:`.ilqr.ILQR`'s backward pass):
        [[l_uu, l_ux, l_u], [l_xu, l_xx, l_x], [l_u^T, l_x^T, 0]], times dt, at the knots k < N."""
        n, nu = us.shape
        nx = xs.shape[1]
        lx, lu = self.running_gradients(xs, us)
        L = np.zeros((n, nu + nx + 1, nu + nx + 1))
        idx_u, idx_x = np.arange(nu), np.arange(nu, nu + nx)
        L[:, idx_u, idx_u] = self.dt * self.R
        L[:, idx_x, idx_x] = self.running_state_curvature(xs)
        L[:, :nu, -1] = L[:, -1, :nu] = lu
        L[:, nu:nu + nx, -1] = L[:, -1, nu:nu + nx] = lx
        extra = getattr(self, "running_hessians", None)      # a cost beyond the quadratic: [u, x] blocks
        if extra is not None:                                # (velocity_limits, MotorLossCost)
            L[:, :nu + nx, :nu + nx] += extra(xs, us)
        return L


@dataclass
class MotorLossCost(QuadraticCost):
    """The quadratic cost plus the motors' braking loss (the energy profile's cost), in actuation space
    (u = zeta): l_loss = w sum_j phi(zeta_j mu_dot_j), mu_dot = S theta_dot, with phi(p) =
    1/2 (sqrt(p^2 + eps^2) - p), a smooth max(-p, 0) that is eps/2 at p = 0. sum_j int max(-p_j, 0) dt is the
    energy loss :mod:`.power` reports: the energy the motors absorb while braking (or while holding the arm
    against gravity with the motor turning the other way, which dominates on this arm).

    Its Hessian for the backward pass is Gauss-Newton's, phi''(p) grad p grad p^T (PSD); the bilinear term
    phi'(p) d2p/(dzeta dmu_dot) is left out, as the dynamics' second derivatives are.
    """
    S: np.ndarray = None                 # structure matrix (mu = S theta)
    loss_weight: float = 0.0             # w, per J of loss (the cost's unit: Nm^2 s)
    loss_epsilon_W: float = 5.0          # eps (W): where phi bends (1 W: slower convergence, no better)
    compiled: bool = True                # total and stage_matrices by the kernel where it is built (False: the
                                         # Python below, the reference)

    def __post_init__(self):
        super().__post_init__()
        self.S = np.ascontiguousarray(self.S, dtype=float)
        if self._limits:
            self.joint_lower, self.joint_upper = (np.ascontiguousarray(x, dtype=float)
                                                  for x in (self.joint_lower, self.joint_upper))

    def _power(self, xs, us):
        mu_dot = xs[:-1, 4:] @ self.S.T                    # (N, 4)
        return us * mu_dot, mu_dot

    def _phi(self, p):
        root = np.sqrt(p * p + self.loss_epsilon_W ** 2)
        return 0.5 * (root - p), 0.5 * (p / root - 1.0), 0.5 * self.loss_epsilon_W ** 2 / root ** 3

    def total(self, xs, us) -> float:
        if self.compiled and kernels.available():
            return kernels.loss_cost(self, xs, us)[0]
        p, _ = self._power(xs, us)
        return super().total(xs, us) + self.dt * self.loss_weight * float(self._phi(p)[0].sum())

    def stage_matrices(self, xs, us) -> np.ndarray:
        if self.compiled and kernels.available():
            return kernels.loss_cost(self, xs, us, matrices=True)[1]
        return super().stage_matrices(xs, us)

    def running_gradients(self, xs, us):
        lx, lu = super().running_gradients(xs, us)
        p, mu_dot = self._power(xs, us)
        d1 = self.dt * self.loss_weight * self._phi(p)[1]
        lx = lx.copy()
        lx[:, 4:] += (d1 * us) @ self.S
        return lx, lu + d1 * mu_dot

    def running_hessians(self, xs, us) -> np.ndarray:
        """(N, 12, 12) over [u, x] (the backward pass's order): dt w phi'' grad p grad p^T."""
        p, mu_dot = self._power(xs, us)
        d2 = self.dt * self.loss_weight * self._phi(p)[2]       # (N, 4)
        n = len(us)
        grad = np.zeros((n, 4, 12))                              # d p_j / d [u, x]
        j = np.arange(4)
        grad[:, j, j] = mu_dot
        grad[:, :, 8:] = us[:, :, None] * self.S[None]
        return np.einsum("nj,nja,njb->nab", d2, grad, grad)

    def weights(self) -> dict:
        return {**super().weights(), "motor_loss_weight": self.loss_weight, "loss_epsilon_W": self.loss_epsilon_W}

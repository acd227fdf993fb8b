"""The torque-limit filter: the motor torques closest to the desired joint torques within the motor limits.

    zeta = argmin_zeta  || W (S^T zeta - tau_des) ||^2 + eps || zeta ||^2
           subject to   -zeta_max <= zeta <= zeta_max            (Nm, per motor)
           and, optionally, |zeta - zeta_prev| <= rate_max * dt  (a torque-rate limit, Nm/s)

With tau = S^T zeta (paper eq. 6) and no active limit the answer is zeta = S^-T tau_des (up to eps);
when a limit is active the remaining motors give the joint torques that W weighs most.

Closed form first: the unconstrained minimiser is zeta* = (S W^2 S^T + eps I)^-1 S W^2 tau_des = M tau_des
(M computed once). The QP is convex, so when zeta* lies strictly inside the bounds (by more than
``ACTIVE_TOL_NM``) it *is* the QP's solution: one 4 x 4 product, no solver (the paper's trajectory activates
no bound). Otherwise OSQP solves it: the Hessian 2 (S W^2 S^T + eps I) and the constraint matrix I are set
up once, each tick only changes q = -2 S W^2 tau_des (and the bounds with a rate limit), warm-started from
the last answer, polishing off. Its answer is clipped onto the bounds so a limit holds exactly, not to
OSQP's tolerance.
"""
from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sparse

ACTIVE_TOL_NM = 1e-6  # a motor within this of its bound counts as "limit active"


class TorqueFilter:
    """One QP per tick; :meth:`apply` writes zeta into ``out`` (Nm) and returns whether a limit was active.

    ``structure_matrix`` is S (mu = S theta); ``zeta_max_Nm`` the per-motor limits (4,);
    ``joint_weight`` the diagonal of W (per joint torque error); ``regularization`` is eps;
    ``rate_limit_Nm_s`` (None = off) bounds the change of each motor torque per tick of ``dt_s``.
    """

    def __init__(self, structure_matrix, zeta_max_Nm, joint_weight=None, regularization=1e-6,
                 rate_limit_Nm_s=None, dt_s=1e-3, eps_abs=1e-7, eps_rel=1e-7, max_iter=200):
        S = np.asarray(structure_matrix, dtype=float)
        n = S.shape[0]
        self.zeta_max = np.broadcast_to(np.asarray(zeta_max_Nm, dtype=float), (n,)).copy()
        w2 = np.ones(n) if joint_weight is None else np.asarray(joint_weight, dtype=float) ** 2
        self.rate_step = None if rate_limit_Nm_s is None else \
            np.broadcast_to(np.asarray(rate_limit_Nm_s, dtype=float) * dt_s, (n,)).copy()
        self.regularization = float(regularization)
        # tau = S^T zeta, so ||W(S^T zeta - tau)||^2 = zeta^T S W^2 S^T zeta - 2 tau^T W^2 S^T zeta + c.
        self._S_W2 = S * w2                          # S W^2 (n, n): q = -2 S W^2 tau
        hessian = 2.0 * (self._S_W2 @ S.T + self.regularization * np.eye(n))
        # the unconstrained minimiser zeta* = M tau (closed form, used whenever no bound is active)
        self._M = np.ascontiguousarray(np.linalg.solve(0.5 * hessian, self._S_W2))
        self._lower_fixed = -self.zeta_max        # the bounds without a rate limit (never written)
        self._q = np.zeros(n)
        self._lower = -self.zeta_max.copy()
        self._upper = self.zeta_max.copy()
        self._previous = np.zeros(n)                 # last output, for the rate limit
        self._slack = np.zeros(n)
        self._margins = np.zeros(2 * n)              # upper - zeta, zeta - lower: one reduction per tick
        self._to_upper, self._to_lower = self._margins[:n], self._margins[n:]
        self._solver = osqp.OSQP()
        self._solver.setup(sparse.csc_matrix(np.triu(hessian)), self._q, sparse.identity(n, format="csc"),
                           self._lower, self._upper, polishing=False, warm_starting=True, verbose=False,
                           eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter)
        # OSQP's Python wrapper rebuilds a results namespace on every solve (about 10 us, more than the
        # solve itself): per tick the extension's solver object is called directly when it is there.
        self._core = getattr(self._solver, "_solver", None)
        if not all(hasattr(self._core, a) for a in ("update_data_vec", "solve", "solution", "info")):
            self._core = None
        self.ticks = 0           # calls of apply()
        self.active_ticks = 0    # calls where a bound was active
        self.failed_solves = 0   # OSQP did not report "solved" (the clipped iterate was used)
        self.last_iterations = 0

    def reset(self, zeta_now=None) -> None:
        """Forget the rate-limit history (e.g. when the motors are enabled); counters are kept."""
        self._previous[:] = 0.0 if zeta_now is None else zeta_now

    def apply(self, tau_des, out) -> bool:
        """zeta (Nm, written to ``out``) for the desired joint torques ``tau_des`` (Nm). True if a limit was active."""
        self.ticks += 1
        lower, upper = self._lower, self._upper
        if self.rate_step is not None:
            np.subtract(self._previous, self.rate_step, out=lower)
            np.maximum(lower, self._lower_fixed, out=lower)
            np.add(self._previous, self.rate_step, out=upper)
            np.minimum(upper, self.zeta_max, out=upper)
        np.dot(self._M, tau_des, out=out)                  # the unconstrained minimiser
        np.subtract(upper, out, out=self._to_upper)
        np.subtract(out, lower, out=self._to_lower)
        if self._margins.min() > ACTIVE_TOL_NM:            # strictly inside: the QP's solution (NaN: not)
            self.last_iterations = 0
            if self.rate_step is not None:
                np.copyto(self._previous, out)
            return False
        return self._solve(tau_des, out)

    def _solve(self, tau_des, out) -> bool:
        """OSQP, for a tick where the unconstrained minimiser leaves the bounds."""
        np.dot(self._S_W2, tau_des, out=self._q)
        self._q *= -2.0
        lower, upper = self._lower, self._upper
        new_l, new_u = (None, None) if self.rate_step is None else (lower, upper)
        if self._core is not None:
            self._core.update_data_vec(q=self._q, l=new_l, u=new_u)
            self._core.solve()
            info, x = self._core.info, self._core.solution.x
        else:
            self._solver.update(q=self._q, l=new_l, u=new_u)
            result = self._solver.solve(raise_error=False)
            info, x = result.info, result.x
        if info.status_val != 1:   # 1 = OSQP_SOLVED
            self.failed_solves += 1
        self.last_iterations = info.iter
        np.minimum(x, upper, out=out)                      # clipped onto the bounds (np.clip kept memory)
        np.maximum(out, lower, out=out)
        if not np.all(np.isfinite(out)):  # a failed solve may return NaN: fall back to the clipped exact map
            np.clip(np.nan_to_num(out), lower, upper, out=out)
        self._previous[:] = out
        np.subtract(upper, out, out=self._slack)
        active = self._slack.min() <= ACTIVE_TOL_NM
        np.subtract(out, lower, out=self._slack)
        active = bool(active or self._slack.min() <= ACTIVE_TOL_NM)
        self.active_ticks += active
        return active

"""iLQR (paper eq. 15, after Tassa et al. 2012/2014) with a box-constrained backward pass for motor torque limits.

One iteration: linearise the RK4 step at every knot (batched, :func:`rk4_derivatives`), run the Riccati
backward pass, then a forward pass with the new policy u = u_k + alpha k_k + K_k (x - x_k), halving alpha
until the actual/expected cost reduction lies in (1e-4, 10). The solver stops when max |k| (Nm) falls below
the step tolerance (converged) or at the iteration cap.

Backward pass. With z = [du, dx, 1] and the next knot's value function as the 9x9 matrix
V = [[V_xx, V_x], [V_x^T, .]], the stage's quadratic model is H = F^T V F + L (13x13), F = [[B, A, 0],
[0, 0, 1]] and L the running cost's Hessian and gradient. The policy du = G [dx; 1] with G = [K | k] gives
the new V = P^T H P, P = [G; I]. Regularisation is added in state space (Tassa: Q_uu + mu B^T B,
Q_ux + mu B^T A) for the policy only; mu grows by ``reg_factor`` after a failed backward pass or line search.

Motor torque limits |zeta_j| <= zeta_max: where the unconstrained step would leave the box, the knot solves
the box QP in motor coordinates (zeta = motor_map u; in joint space this is the polytope |S^-T tau| <=
zeta_max) with OSQP, then the exact solution on its active set; clamped motors get no feedback (Tassa 2014).
In the forward pass a control that leaves the box is projected onto it in the metric of the knot's Q_uu
(a per-motor clip would break couplings the cost imposes, e.g. zeta_3 = zeta_4 under joint space's large
R_44, and stall the line search), so every control of the result satisfies the limits exactly.

One solver for every problem of the package: the arm's rigid RK4 steps (:class:`ArmSteps`, the goal
planner and ``beltarm plan``) and the compliant arm with the command delay (``belt_lqr.BeltSteps``, the
belt-aware tracking gains) are both *steps* objects (``nx``, ``nu``, ``motor_map``, ``rollout``,
``derivatives``), the costs give the stage matrices (``stage_matrices``). The per-knot loops run compiled
when :mod:`.kernels` applies (the rollout, the RK4 derivatives, the backward pass with its box policy, the
goal planner's cost; the same algebra as the Python loops here and in :mod:`.cost`, which stay as the
reference and the fallback).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg import lapack

from . import kernels
from .cost import QuadraticCost
from .dynamics import ArmDynamics
from .integrator import rk4_derivatives, rollout

NX, NU = 8, 4      # the arm's state and control (other steps objects bring their own sizes)
NZ = NU + NX + 1   # z = [du, dx, 1]


@dataclass
class ILQROptions:
    max_iterations: int = 200
    step_tolerance: float = 1e-3       # Nm: stop when max |feed-forward step k| is below
    backtracking: float = 0.5          # alpha <- alpha * backtracking
    max_backtracks: int = 12
    accept_ratio: tuple = (1e-4, 10.0)  # accept when actual / expected reduction lies inside
    reg_initial: float = 0.0
    reg_min: float = 1e-6              # the first non-zero regularisation
    reg_factor: float = 1000.0         # raise per failed backward pass (or line search), lower per success
    reg_max: float = 1e10
    max_extrapolation: float = 8.0     # longest step tried beyond alpha = 1 (1: plain backtracking)
    time_budget_s: float | None = None  # stop (not converged) once a solve has run this long (s)
    cost_tolerance: float = 0.0        # also converged once an accepted step lowers J by less than this fraction


@dataclass
class ILQRResult:
    xs: np.ndarray            # (N+1, 8) states
    us: np.ndarray            # (N, 4) controls (tau or zeta, Nm)
    gains: np.ndarray         # (N, 4, 8) K of the last backward pass: u = us + K (x - xs)
    cost: float
    iterations: int
    converged: bool
    solve_s: float
    history: list = field(default_factory=list)   # per iteration: cost, alpha, reg, max_step
    timings_s: dict = field(default_factory=dict)  # derivatives / backward / forward totals
    initial_cost: float = float("nan")             # J of the initial rollout


class MotorBoxQP:
    """min 1/2 w^T P w + q^T w  s.t.  lo <= w <= hi, for 4 variables: OSQP on the Jacobi-scaled problem
    finds the active set, then the free variables are solved exactly with the clamped ones fixed."""

    def __init__(self, n: int = NU):
        self.n = n
        self.rows, self.cols = np.triu_indices(n)
        order = np.lexsort((self.rows, self.cols))          # CSC: column-major upper triangle
        self.rows, self.cols = self.rows[order], self.cols[order]
        P = sp.csc_matrix((np.ones(len(self.rows)), (self.rows, self.cols)), shape=(n, n))
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(n), sp.identity(n, format="csc"), -np.ones(n), np.ones(n),
                          polishing=False, verbose=False, eps_abs=1e-9, eps_rel=1e-9, max_iter=10000)

    def solve(self, P: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        """(w, clamped): the minimiser and the mask of variables held at a bound by the gradient."""
        d = 1.0 / np.sqrt(np.diag(P))
        Ps = P * np.outer(d, d)
        self.solver.update(Px=Ps[self.rows, self.cols], q=q * d, l=lo / d, u=hi / d)
        w = np.clip(d * self.solver.solve(raise_error=False).x, lo, hi)
        grad = P @ w + q
        tol = 1e-7 * (1.0 + hi - lo)
        at_lo, at_hi = (w <= lo + tol) & (grad > 0), (w >= hi - tol) & (grad < 0)
        clamped = at_lo | at_hi
        free = ~clamped
        exact = np.where(at_lo, lo, hi)
        if free.any():
            exact[free] = -np.linalg.solve(P[np.ix_(free, free)], q[free] + P[np.ix_(free, clamped)] @ exact[clamped])
            if ((exact[free] < lo[free] - tol[free]) | (exact[free] > hi[free] + tol[free])).any():
                return w, clamped            # the active set was not the optimum's: keep OSQP's answer
        return np.clip(exact, lo, hi), clamped


class ArmSteps:
    """The rigid arm's RK4 steps with zero-order hold for the solver: the forward pass and the steps'
    derivatives, compiled (:mod:`.kernels`) when the model is a chain they handle, else the Python loops
    of :mod:`.integrator`."""

    def __init__(self, dyn: ArmDynamics, dt: float):
        self.dyn, self.dt = dyn, dt
        self.nx, self.nu = dyn.nx, dyn.nu
        self.motor_map = dyn.motor_map
        self.chain = kernels.chain_of(dyn.model) if kernels.available() else None
        self._control_map = None if dyn.joint_control else np.ascontiguousarray(dyn.control_map)
        identity = np.array_equal(dyn.motor_map, np.eye(dyn.nu))
        self._motor_map = None if identity else np.ascontiguousarray(dyn.motor_map)
        self._motor_inv = None if identity else np.linalg.inv(dyn.motor_map)

    @property
    def compiled(self) -> bool:
        return self.chain is not None

    def rollout(self, x0, u_ff, gains=None, x_ref=None, limit=None, H=None, project=None):
        """xs, us of u_k = u_ff[k] + gains[k] (x_k - x_ref[k]); outside the box ``limit``: projected in the
        metric of H's Q_uu (compiled) or by ``project(k, u)`` (Python), else clipped in motor space."""
        if self.chain is None:
            return rollout(self.dyn, x0, u_ff, self.dt, gains, x_ref, limit, project)
        offset = u_ff if gains is None else u_ff - np.einsum("kij,kj->ki", gains, x_ref[:len(u_ff)])
        return kernels.rollout(self.chain, x0, offset, gains, self._control_map, limit, self._motor_map,
                               self._motor_inv, H if limit is not None else None, self.dt)

    def derivatives(self, xs, us) -> np.ndarray:
        """[A B] (N, nx, nx + nu) of the steps at the knots xs (N, nx), us (N, nu)."""
        if self.chain is None:
            return rk4_derivatives(self.dyn, xs, us, self.dt)
        return kernels.derivatives(self.chain, xs, us, self._control_map, self.dt)


class ILQR:
    """iLQR on the steps of ``dyn`` (an :class:`.dynamics.ArmDynamics`: its RK4 steps, or a steps object of
    the same interface as :class:`ArmSteps`) with ``cost``; ``motor_limit`` (nu,) Nm bounds |zeta| (None:
    no limits)."""

    def __init__(self, dyn, cost: QuadraticCost, dt: float,
                 motor_limit: np.ndarray | None = None, options: ILQROptions | None = None):
        self.steps = ArmSteps(dyn, dt) if isinstance(dyn, ArmDynamics) else dyn
        self.dyn, self.cost, self.dt = dyn, cost, dt
        self.nx, self.nu = self.steps.nx, self.steps.nu
        self.motor_limit = None if motor_limit is None else np.asarray(motor_limit, dtype=float)
        self.options = options or ILQROptions()
        self.motor_map = self.steps.motor_map               # zeta = motor_map u
        self.control_of_motor = np.linalg.inv(self.motor_map)   # u = control_of_motor zeta
        self._identity_map = np.array_equal(self.motor_map, np.eye(self.nu))
        self._qp = MotorBoxQP(self.nu) if self.motor_limit is not None else None
        self.compiled = kernels.available()                 # the backward pass (any steps object)

    # ------------------------------------------------------------------ the problem's pieces
    def rollout(self, x0, u_ff, gains=None, x_ref=None, H=None):
        """Forward pass; with the stage models H, a control outside the box is projected onto it in the
        metric of Q_uu (the feasible control the quadratic model prefers), else clipped per motor."""
        project = None
        nu = self.nu
        if H is not None and self.motor_limit is not None:
            T, limit = self.control_of_motor, self.motor_limit

            def project(k, u):
                Qww = T.T @ H[k, :nu, :nu] @ T
                w, _ = self._qp.solve(Qww, -Qww @ (self.motor_map @ u), -limit, limit)
                return T @ w
        return self.steps.rollout(x0, u_ff, gains, x_ref, self.motor_limit, H, project)

    def _stage_models(self, xs, us):
        """F (N, nx+1, nz) and L (N, nz, nz) of the backward pass at the nominal trajectory (nz = nu + nx + 1)."""
        n = len(us)
        nx, nu = self.nx, self.nu
        nz = nu + nx + 1
        AB = self.steps.derivatives(xs[:-1], us)
        F = np.zeros((n, nx + 1, nz))
        F[:, :nx, :nu] = AB[:, :, nx:]
        F[:, :nx, nu:nu + nx] = AB[:, :, :nx]
        F[:, nx, nz - 1] = 1.0
        return F, self.cost.stage_matrices(xs, us)

    def _terminal_value(self, x_n):
        terminal = getattr(self.cost, "terminal_value", None)
        if terminal is not None:
            return terminal(x_n)
        nx = self.nx
        V = np.zeros((nx + 1, nx + 1))
        V[np.arange(nx), np.arange(nx)] = self.cost.Qf
        V[:nx, nx] = V[nx, :nx] = self.cost.terminal_gradient(x_n)
        return V

    # ------------------------------------------------------------------ backward pass
    def backward(self, F, L, x_n, us, reg, compiled: bool | None = None):
        """Policies G (N, nu, nx+1) = [K | k] and the stage models H (N, nz, nz); None if Q_uu is not PD.
        ``compiled``: the kernel (default: when available) or the Python loop (the reference)."""
        limit = self.motor_limit
        z_nom = None if limit is None else us @ self.motor_map.T
        if self.compiled if compiled is None else compiled:
            return kernels.backward(F, L, self._terminal_value(x_n), reg, limit, z_nom,
                                    None if self._identity_map else self.motor_map,
                                    None if self._identity_map else self.control_of_motor)
        nx, nu = self.nx, self.nu
        nz = nu + nx + 1
        n = len(F)
        G = np.empty((n, nu, nx + 1))
        Hs = np.empty((n, nz, nz))
        V = self._terminal_value(x_n)
        P = np.zeros((nz, nx + 1))
        P[nu:] = np.eye(nx + 1)
        FtF = np.einsum("nij,nik->njk", F[:, :nx], F[:, :nx]) * reg if reg > 0 else None
        if limit is not None:
            bound = limit * (1.0 + 1e-12)
            motor_map = None if self._identity_map else self.motor_map
        dposv = lapack.dposv
        matmul = np.matmul
        for k in range(n - 1, -1, -1):
            Fk = F[k]
            H = Hs[k]
            matmul(Fk.T, V @ Fk, out=H)
            H += L[k]
            Hr = H if FtF is None else H + FtF[k]
            _, X, info = dposv(Hr[:nu, :nu], Hr[:nu, nu:])
            if info != 0:
                return None
            P[:nu] = -X
            if limit is not None:
                step = X[:, nx] if motor_map is None else motor_map @ X[:, nx]
                if (np.abs(z_nom[k] - step) > bound).any():
                    P[:nu] = self._box_policy(Hr, z_nom[k])
            G[k] = P[:nu]
            V = P.T @ (H @ P)
        return G, Hs

    def _box_policy(self, H, z_nom):
        """G = [K | k] at a knot where the step would leave the motor torque box (Tassa 2014, in motor space)."""
        nx, nu = self.nx, self.nu
        T = self.control_of_motor                     # du = T dw, dw: motor torque step (Nm)
        Qww = T.T @ H[:nu, :nu] @ T
        Qwz = T.T @ H[:nu, nu:]                       # [Q_wx | q_w] (nu, nx+1)
        q_w = Qwz[:, nx]
        lo, hi = -self.motor_limit - z_nom, self.motor_limit - z_nom
        w, clamped = self._qp.solve(Qww, q_w, lo, hi)
        free = ~clamped
        Gw = np.zeros((nu, nx + 1))
        Gw[:, nx] = w
        if free.any():   # feedback on the free motors only
            Gw[free, :nx] = -np.linalg.solve(Qww[np.ix_(free, free)], Qwz[free, :nx])
        return T @ Gw

    # ------------------------------------------------------------------ the solver
    def solve(self, x0: np.ndarray, us_init: np.ndarray, callback=None,
              gains_init: np.ndarray | None = None, xs_init: np.ndarray | None = None) -> ILQRResult:
        """Optimise from the controls ``us_init`` (N, 4), rolled out open loop or, with ``gains_init``
        (N, 4, 8) and ``xs_init`` (N+1, 8), under u = us_init + gains_init (x - xs_init).
        ``callback(dict)`` gets each iteration's record."""
        o = self.options
        t_start = time.perf_counter()
        timings = {"derivatives": 0.0, "backward": 0.0, "forward": 0.0}
        xs, us = self.rollout(x0, np.asarray(us_init, dtype=float), gains_init, xs_init)
        J = J_initial = self.cost.total(xs, us)
        nx = self.nx
        reg = o.reg_initial
        history = []
        converged = False
        G = None
        iteration = 0
        extrapolation_cap = 2.0
        deadline = None if o.time_budget_s is None else t_start + o.time_budget_s
        iteration_s = 0.0                            # the last iteration's wall time
        while iteration < o.max_iterations:
            # within the budget: stop before an iteration that would end past it (as long as the last one)
            if deadline is not None and time.perf_counter() + iteration_s >= deadline:
                break
            iteration += 1
            t0 = time.perf_counter()
            F, L = self._stage_models(xs, us)
            t1 = time.perf_counter()
            timings["derivatives"] += t1 - t0
            out = self.backward(F, L, xs[-1], us, reg)
            timings["backward"] += time.perf_counter() - t1
            if out is None:                           # Q_uu not positive definite
                reg = max(o.reg_min, reg * o.reg_factor)
                if reg > o.reg_max:
                    break
                continue
            G, Hs = out
            ks = G[:, :, nx]
            max_step = float(np.abs(ks).max())
            if max_step < o.step_tolerance:
                converged = True
                history.append({"iteration": iteration, "cost": J, "alpha": 0.0, "reg": reg, "max_step": max_step})
                if callback:
                    callback(history[-1])
                break
            d1 = float(np.einsum("ni,ni->", ks, Hs[:, :self.nu, -1]))
            d2 = float(np.einsum("ni,nij,nj->", ks, Hs[:, :self.nu, :self.nu], ks))
            t2 = time.perf_counter()
            alpha, accepted = 1.0, False
            for _ in range(o.max_backtracks + 1):
                xs_new, us_new = self.rollout(x0, us + alpha * ks, G[:, :, :nx], xs, Hs)
                J_new = self.cost.total(xs_new, us_new)
                expected = -(alpha * d1 + 0.5 * alpha * alpha * d2)
                if expected > 0:
                    ratio = (J - J_new) / expected
                    accepted = o.accept_ratio[0] < ratio < o.accept_ratio[1]
                else:                                  # no predicted decrease: take any actual one
                    accepted = J_new < J
                if accepted and np.isfinite(J_new):
                    break
                accepted = False
                alpha *= o.backtracking
            if accepted and alpha == 1.0 and o.max_extrapolation > 1.0:
                # Gauss-Newton overestimates the curvature along slow directions (the dynamics' second
                # derivatives are left out): fit J(alpha) ~ J + d1 alpha + b alpha^2 / 2 through J(1) and,
                # if its minimum lies beyond 1, try that longer step once.
                # The fit holds near alpha = 1 only: the step tried is capped, the cap doubled after a
                # success and halved (down to 2) after a failure.
                b = 2.0 * (J_new - J - d1)
                if b > 0 and -d1 / b > 1.5:
                    alpha_fit = min(-d1 / b, extrapolation_cap)
                    xs_fit, us_fit = self.rollout(x0, us + alpha_fit * ks, G[:, :, :nx], xs, Hs)
                    J_fit = self.cost.total(xs_fit, us_fit)
                    if J_fit < J_new:
                        xs_new, us_new, J_new, alpha = xs_fit, us_fit, J_fit, alpha_fit
                        extrapolation_cap = min(2.0 * extrapolation_cap, o.max_extrapolation)
                    else:
                        extrapolation_cap = max(0.5 * extrapolation_cap, 2.0)
            timings["forward"] += time.perf_counter() - t2
            iteration_s = time.perf_counter() - t0
            if accepted:
                small = o.cost_tolerance > 0 and J - J_new < o.cost_tolerance * abs(J)
                xs, us, J = xs_new, us_new, J_new
                reg = reg / o.reg_factor if reg / o.reg_factor >= o.reg_min else 0.0
            else:
                reg = max(o.reg_min, reg * o.reg_factor)
            history.append({"iteration": iteration, "cost": J, "alpha": alpha if accepted else 0.0,
                            "reg": reg, "max_step": max_step})
            if callback:
                callback(history[-1])
            if accepted and small:
                converged = True
                break
            if reg > o.reg_max:
                break
        if G is None:   # no successful backward pass: no gains to give
            G = np.zeros((len(us), self.nu, nx + 1))
        return ILQRResult(xs=xs, us=us, gains=G[:, :, :nx].copy(), cost=J, iterations=iteration,
                          converged=converged, solve_s=time.perf_counter() - t_start, history=history,
                          timings_s=timings, initial_cost=J_initial)

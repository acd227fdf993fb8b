"""Belt-aware tracking: iLQR on the compliant arm with the one-tick delay, its TVLQR gains and a Kalman observer.

The solver of the three parts (crocoddyl's split): the dynamics are :mod:`.compliant_dynamics`, the
discrete delayed model and its linearisation :mod:`.delayed`; here the problem and its solution.

Given a planned (rigid-model) trajectory, :func:`plan_belt_tracking` finds the compliant model's nominal
motion that follows it, and the feedback about that motion:

* the horizon is the trajectory's ticks j = -1 .. N-1 (the tick before the start computes interval 0's
  command), i.e. N+1 decisions w_j = the command of interval j+1, from z_{-1} = the arm at rest at the start
  (belts stretched for gravity, the pending command the holding torque);
* cost: sum_j 1/2 (z_j - z_ref,j)^T Q (z_j - z_ref,j) + 1/2 (w_j - w_ref,j)^T R (w_j - w_ref,j) + terminal
  1/2 e^T Q_f e, with z_ref the plan's theta, theta_dot (the belts' mu, mu_dot follow freely, weighted
  only through the belt *stretch rate* mu_dot - S theta_dot, which damps the belts' ringing), w_ref the
  plan's motor torques + the model correction, and a terminal cost that asks for rest at the goal with the
  belts still (no residual vibration after the end);
* iLQR iterations (linearise, Riccati backward pass, forward rollout with line search) on the nonlinear
  delayed model; the last backward pass's K_j are the time-varying LQR gains about the nominal (TVLQR);
* a time-varying Kalman filter (forward Riccati on the same linearisation) with the motors' measurements
  y = [mu, mu_dot] (quantised encoders) estimates the joint side (theta, theta_dot), the belt state and
  the unknowns q = [d, epsilon, m], random walks: a joint torque disturbance d per joint (joint friction,
  model errors), each belt's relative stiffness error epsilon (its torque (1 + epsilon) K_mu stretch: the
  extra torque epsilon times the nominal's stiffness torque, linear in epsilon) and the payload's mass
  error m (its joint torques m times the payload's inverse-dynamics regressor along the nominal motion);
  the pending command is known exactly;
* q is fed back too (the gain's last nine columns): the command cancels d and the payload's torques
  through the belts, about the state they shift the nominal to (the belts stretched differently, the
  motors pushing S^-T d less), which makes the regulator offset-free at rest: integral action.

Why these unknowns. At rest the encoders give mu only, and theta = S^-1 (mu - K_mu^-1 beta) is exact only
when the belt torques beta and the stiffness are known. A disturbance beside the motors' command (the
first design) put a payload's missing gravity torque into beta and so into theta: 20 % more payload read as
a joint-angle offset the regulator held (0.7 mrad on the paper task), and a belt 20 % softer left 0.5 mrad
that no disturbance state can see at rest. Both show during the motion (the payload as torque in step
with the acceleration, the stiffness in how the belts stretch and ring), where the filter learns m and
epsilon; at rest (row N, the goal's observer) they are not observable apart from d, and stay as the
motion left them.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are

from ..model.arm import Arm, inverse_dynamics_difference, load_arm
from .compliant_dynamics import MU, MU_DOT, NQ, NU, NX, THETA, THETA_DOT, CompliantDynamics, CompliantParameters
from .delayed import NZ, linearise, rollout
from .ilqr import ILQR, ILQROptions
from .library import Trajectory

NY = 2 * NQ          # measured: mu, mu_dot


@dataclass
class BeltWeights:
    # chosen by a sweep against the tracking targets on 2 trajectories x 5 plants (nominal, K_mu x 0.8 / 1.2,
    # payload 0.8 / 1.2 kg; docs/design.md section 8): the values with every figure within its target
    theta: float = 2e5              # per rad^2 (each tick)
    theta_dot: float = 70.0         # per (rad/s)^2
    stretch_rate: float = 1.0       # (mu_dot - S theta_dot)^2, per (rad/s)^2
    command: float = 1.0            # (w - w_ref)^2 per Nm^2
    terminal_theta: float = 6e7
    terminal_theta_dot: float = 1e4
    terminal_stretch_rate: float = 1e3
    terminal_stretch: float = 1e5   # (mu - S theta - the goal's static stretch)^2 at t_N, per rad^2
    # Kalman filter: process noise (per tick) and measurement noise (standard deviations)
    accel_noise_rad_s: float = 2e-3          # joint-velocity change per tick left unexplained (rad/s)
    rotor_noise_rad_s: float = 2e-2          # motor-velocity change per tick left unexplained (rad/s)
    angle_noise_rad: float = 5e-4            # encoder (MIT 16 bit over 50 rad: 0.76 mrad quantum)
    disturbance_noise_Nm: float = 0.06       # random walk per tick of the joint torque disturbance d
    stiffness_prior: float = 0.3             # each belt's relative stiffness error epsilon at the start (std)
    stiffness_noise: float = 1e-3            # its random walk per tick
    payload_prior_kg: float = 0.3            # the payload's mass error at the start (std)
    payload_noise_kg: float = 3e-3           # its random walk per tick
    hold_noise_scale: float = 0.3            # the goal's observer: process noise scaled (slower than tracking's:
    #                                          it averages the encoders' quanta)
    velocity_noise_rad_s: float = 0.5        # velocity field: 12 bit over 400 rad/s (0.1 rad/s quantum), and at rest
    #                                          it reads half a quantum off (zero is no code point): a bias, trusted little

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class BeltPlan:
    """The belt-aware tracking data of a trajectory (N intervals); index k < N = the command of interval k,
    computed in tick k-1 from the state there; row N = the regulator at the goal (steady state)."""

    state: np.ndarray            # (N+1, 29) nominal z at tick k-1: [theta, theta_dot, mu, mu_dot, pending, q = 0]
    command: np.ndarray          # (N+1, 4) nominal command of interval k (Nm, MIT torque field)
    gain: np.ndarray             # (N+1, 4, 29) u_k = command[k] + gain[k] (state[k] - z)
    transition: np.ndarray       # (N+1, 16, 29) dx at tick k-1 = transition[k] dz at tick k-2 (k >= 1)
    observer_gain: np.ndarray    # (N+1, 25, 8) Kalman gain of [x, q] at tick k-1 on [mu, mu_dot] innovations
    final_state: np.ndarray      # (16,) nominal x at t_N
    meta: dict = field(default_factory=dict)


def _cost_matrices(dyn: CompliantDynamics, w: BeltWeights):
    S = dyn.S
    rate = np.zeros((NQ, NZ))        # mu_dot - S theta_dot
    rate[:, MU_DOT] = np.eye(NQ)
    rate[:, THETA_DOT] = -S

    stretch = np.zeros((NQ, NZ))     # mu - S theta
    stretch[:, MU] = np.eye(NQ)
    stretch[:, THETA] = -S

    def build(q_theta, q_theta_dot, q_rate, q_stretch=0.0):
        Q = np.zeros((NZ, NZ))
        Q[THETA, THETA] = q_theta * np.eye(NQ)
        Q[THETA_DOT, THETA_DOT] += q_theta_dot * np.eye(NQ)
        Q += q_rate * rate.T @ rate + q_stretch * stretch.T @ stretch
        return Q

    return (build(w.theta, w.theta_dot, w.stretch_rate),
            build(w.terminal_theta, w.terminal_theta_dot, w.terminal_stretch_rate, w.terminal_stretch),
            w.command * np.eye(NU))


class BeltSteps:
    """The delayed compliant model's ticks as the solver's steps (:class:`.ilqr.ArmSteps`' interface):
    z_{j+1} = [F(x_j, p_j; v_des_j), w_j], each command clipped to the motors' ``limit``."""

    def __init__(self, dyn: CompliantDynamics, v_des: np.ndarray, h: float, limit: np.ndarray):
        self.dyn, self.v_des, self.h, self.limit = dyn, v_des, h, limit
        self.nx, self.nu = NZ, NU
        self.motor_map = np.eye(NU)              # the decisions are the motor torques

    def rollout(self, x0, u_ff, gains=None, x_ref=None, limit=None, H=None, project=None):
        """w_j = u_ff[j] + gains[j] (z_j - x_ref[j]), clipped to the motors' limits (the solver's box is off)."""
        return rollout(self.dyn, x0, u_ff, self.v_des, self.h, None if gains is None else -gains, x_ref, self.limit)

    def derivatives(self, xs, us) -> np.ndarray:
        A, B, _ = linearise(self.dyn, xs, self.v_des, self.h)
        return np.concatenate([A, B], axis=2)


@dataclass
class TrackingCost:
    """sum_j 1/2 (z_j - z_ref,j)^T Q (z_j - z_ref,j) + 1/2 (w_j - w_ref,j)^T R (w_j - w_ref,j) + terminal
    1/2 e_N^T Q_f e_N (full matrices), with the stage matrices the solver's backward pass takes."""

    Q: np.ndarray
    R: np.ndarray
    Qf: np.ndarray
    z_ref: np.ndarray      # (N+1, 20)
    w_ref: np.ndarray      # (N, 4)

    def total(self, zs, ws) -> float:
        e, u = zs - self.z_ref, ws - self.w_ref
        return float(0.5 * (np.einsum("ki,ij,kj->", e[:-1], self.Q, e[:-1]) + np.einsum("ki,ij,kj->", u, self.R, u))
                     + 0.5 * e[-1] @ self.Qf @ e[-1])

    def stage_matrices(self, zs, ws) -> np.ndarray:
        """L (N, nz, nz) over [dw, dz, 1]: [[R, 0, l_w], [0, Q, l_z], [l_w^T, l_z^T, 0]]."""
        n, nu, nx = len(ws), NU, NZ
        L = np.zeros((n, nu + nx + 1, nu + nx + 1))
        L[:, :nu, :nu] = self.R
        L[:, nu:nu + nx, nu:nu + nx] = self.Q
        lw = (ws - self.w_ref) @ self.R.T
        lz = (zs[:-1] - self.z_ref[:-1]) @ self.Q.T
        L[:, :nu, -1] = L[:, -1, :nu] = lw
        L[:, nu:nu + nx, -1] = L[:, -1, nu:nu + nx] = lz
        return L

    def terminal_value(self, z_n) -> np.ndarray:
        V = np.zeros((NZ + 1, NZ + 1))
        V[:NZ, :NZ] = self.Qf
        V[:NZ, NZ] = V[NZ, :NZ] = self.Qf @ (z_n - self.z_ref[-1])
        return V


# the solver's options for the tracking problem: any decrease accepted (no ratio band, no extrapolation),
# halving 8 times at most, no regularisation (a failed line search ends the solve), no step tolerance:
# converged once an accepted step gains less than 1e-4 of the cost
BELT_OPTIONS = dict(step_tolerance=0.0, backtracking=0.5, max_backtracks=7, accept_ratio=(0.0, np.inf),
                    reg_initial=0.0, reg_min=1.0, reg_max=0.0, max_extrapolation=1.0, cost_tolerance=1e-4)


NP = 2 * NQ + 1      # the observer's unknowns q = [d, epsilon, m]: a joint torque disturbance (Nm), each belt's
#                      relative stiffness error (its torque is (1 + epsilon) K_mu stretch) and the payload's
#                      mass error (kg, a point mass at the tool frame as the config places the payload)
NS = NX + NP         # the observer's state s = [x, q]
NE = NZ + NP         # the state the file's gains act on: z = [x, pending command, q]
D_, EPS, MASS = slice(NX, NX + NQ), slice(NX + NQ, NX + 2 * NQ), slice(NX + 2 * NQ, NS)      # in s


def payload_regressor(arm: Arm, theta: np.ndarray, theta_dot: np.ndarray, theta_ddot: np.ndarray) -> np.ndarray:
    """(n, 4) joint torques (Nm) of 1 kg more payload at the tool frame along the motion (inverse dynamics
    are linear in the mass: ID with the payload + 1 kg minus ID with it); zeros without a tool frame."""
    if arm.tool_frame is None:
        return np.zeros_like(theta)
    heavier = load_arm(arm.config, payload_kg=arm.payload_kg + 1.0).model
    return inverse_dynamics_difference(heavier, arm.model, theta, theta_dot, theta_ddot)


def belt_stiffness_torque(dyn: CompliantDynamics, zs: np.ndarray) -> np.ndarray:
    """K_mu (mu - S theta) (..., 4) (Nm) at the states zs (..., >= 16): what epsilon scales."""
    return dyn.p.K_mu * (zs[..., MU] - zs[..., THETA] @ dyn.S.T)


def unknowns_input(E: np.ndarray, stiffness_torque: np.ndarray, payload: np.ndarray) -> np.ndarray:
    """(..., 16, 9) effect on x+ of q = [d, epsilon, m] from linearise's E (..., 16, 8) of the unmodelled
    joint and belt torques: the belts' extra torque is epsilon * the stiffness torque of the tick, the
    payload's extra joint torque -m * its regressor ``payload`` (..., 4: the torques 1 kg more needs)."""
    G = np.zeros(E.shape[:-1] + (NP,))
    G[..., :2 * NQ] = E
    G[..., NQ:2 * NQ] *= stiffness_torque[..., None, :]
    G[..., 2 * NQ] = -np.einsum("...ij,...j->...i", E[..., :NQ], payload)    # the payload's torques resist
    return G


def observer_transition(A: np.ndarray, G: np.ndarray) -> np.ndarray:
    """F (25, 25) of s = [x, q] from the augmented model's A (20, 20) and the unknowns' input G (16, 9):
    x+ = A_x x + G q (+ A_p p, the pending command: known), q+ = q."""
    F = np.zeros((NS, NS))
    F[:NX, :NX] = A[:NX, :NX]
    F[:NX, NX:] = G
    F[NX:, NX:] = np.eye(NP)
    return F


def unknowns_gain(G: np.ndarray, dyn: CompliantDynamics, stiffness_torque: np.ndarray,
                  payload: np.ndarray) -> np.ndarray:
    """H (..., 4, 9): the command fed back from q about the state q shifts the nominal to,
    u = u_nom - G (z - z_nom - D q) - [S^-T, 0, -S^-T Y] q = u_nom - G (z - z_nom) - H q. D's joint torque d:
    pending and belt torques S^-T d lower, the belts K_mu^-1 S^-T d less stretched; D's epsilon: the same
    belt torque from a stretch (1 + epsilon) times shorter; D's m: as d = -m Y (Y = ``payload``, the
    regressor: the command then carries the payload's own inverse dynamics). G (..., 4, 20),
    stiffness_torque and payload (..., 4)."""
    S_inv_T = np.linalg.inv(dyn.S_T)
    K = dyn.p.K_mu
    D = np.zeros(stiffness_torque.shape[:-1] + (NZ, NP))
    D[..., MU, :NQ] = -S_inv_T / K[:, None]
    D[..., NX:, :NQ] = -S_inv_T
    D[..., MU, NQ:2 * NQ] = np.eye(NQ) * (-stiffness_torque / K)[..., None, :]
    direct = np.zeros(stiffness_torque.shape[:-1] + (NQ, NP))
    direct[..., :NQ] = S_inv_T
    H = direct - G @ D
    H[..., 2 * NQ] = -np.einsum("...ij,...j->...i", H[..., :NQ], payload)
    return H


def _noise(weights: BeltWeights, h: float):
    """(C, W, V) of the observer: y = C s and the process / measurement noise covariances."""
    C = np.zeros((NY, NS))
    C[:NQ, MU] = np.eye(NQ)
    C[NQ:, MU_DOT] = np.eye(NQ)
    W = np.zeros((NS, NS))
    W[D_, D_] = weights.disturbance_noise_Nm ** 2 * np.eye(NQ)
    W[EPS, EPS] = weights.stiffness_noise ** 2 * np.eye(NQ)
    W[MASS, MASS] = weights.payload_noise_kg ** 2
    W[THETA_DOT, THETA_DOT] = weights.accel_noise_rad_s ** 2 * np.eye(NQ)
    W[THETA, THETA] = (0.5 * h * weights.accel_noise_rad_s) ** 2 * np.eye(NQ)
    W[MU_DOT, MU_DOT] = weights.rotor_noise_rad_s ** 2 * np.eye(NQ)
    W[MU, MU] = (0.5 * h * weights.rotor_noise_rad_s) ** 2 * np.eye(NQ)
    V = np.diag([weights.angle_noise_rad ** 2] * NQ + [weights.velocity_noise_rad_s ** 2] * NQ)
    return C, W, V


def steady_state_gains(A, B, G, Q, R, weights: BeltWeights, h: float):
    """Infinite-horizon LQR (K, P) and Kalman gain L (25, 8) of the time-invariant (A, B; G the unknowns'
    input): the goal's regulator. At rest the belts' stiffness errors and the payload's are not observable
    apart from the joint disturbance (all only shift the rest state): the goal's observer keeps epsilon and
    m as the motion left them (their rows of L are zero) and estimates x and d."""
    P = solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    C, W, V = _noise(weights, h)
    keep = np.r_[0:NX + NQ]                           # [x, d]
    W = (W * weights.hold_noise_scale ** 2)[np.ix_(keep, keep)]
    F = observer_transition(A, G)[np.ix_(keep, keep)]
    C = C[:, keep]
    Pk = solve_discrete_are(F.T, C.T, W + 1e-14 * np.eye(len(keep)), V)          # a priori covariance
    L = np.zeros((NS, NY))
    L[keep] = np.linalg.solve(C @ Pk @ C.T + V, C @ Pk).T
    return K, P, L


def kalman_gains(A, G, weights: BeltWeights, h: float):
    """Time-varying Kalman gains L_j (n, 25, 8) of s = [x, q] for y = [mu, mu_dot] along the transitions
    (A, G)."""
    n = len(A)
    C, W, V = _noise(weights, h)
    P = np.zeros((NS, NS))              # the start: at rest, known (the first tick initialises from y)
    P[THETA, THETA] = (1e-3) ** 2 * np.eye(NQ)
    P[THETA_DOT, THETA_DOT] = (1e-2) ** 2 * np.eye(NQ)
    P[MU, MU] = (1e-3) ** 2 * np.eye(NQ)
    P[MU_DOT, MU_DOT] = (1e-1) ** 2 * np.eye(NQ)
    P[D_, D_] = (0.05) ** 2 * np.eye(NQ)
    P[EPS, EPS] = weights.stiffness_prior ** 2 * np.eye(NQ)
    P[MASS, MASS] = weights.payload_prior_kg ** 2
    L = np.zeros((n, NS, NY))
    for j in range(n):
        if j > 0:
            F = observer_transition(A[j - 1], G[j - 1])
            P = F @ P @ F.T + W
        Lj = np.linalg.solve(C @ P @ C.T + V, C @ P).T          # (25, 8)
        L[j] = Lj
        P = (np.eye(NS) - Lj @ C) @ P
        P = 0.5 * (P + P.T)
    return L


def plan_belt_tracking(arm: Arm, trajectory: Trajectory, correction: np.ndarray | None = None,
                       weights: BeltWeights | None = None, iterations: int = 6, K_mu_scale: float = 1.0,
                       log=None) -> BeltPlan:
    """The compliant nominal, TVLQR gains and Kalman gains for ``trajectory`` on ``arm`` (the physical arm:
    ee_inertia_scale 1). ``correction`` (N, 4) joint torques: the feed-forward correction the daemon adds."""
    t_start = time.perf_counter()
    w8 = weights or BeltWeights()
    h = trajectory.dt
    n = trajectory.n_intervals
    q0 = trajectory.joint_angle[0]
    dyn = CompliantDynamics(arm, CompliantParameters.of_arm(arm, q0, K_mu_scale))
    S, S_inv = dyn.S, arm.transmission.S_inv
    x_start, u_start = dyn.equilibrium(q0)
    x_goal, u_goal = dyn.equilibrium(trajectory.joint_angle[-1])

    # the plan's commands of intervals 0..N-1, then the goal's holding torque (interval N)
    tau = trajectory.joint_torque + (0.0 if correction is None else correction)
    w_ref = np.vstack([tau @ S_inv, u_goal])                         # zeta = S^-T tau  (N+1, 4)
    # the reference at ticks -1 .. N: the plan's joint motion (at rest before the start)
    theta = np.vstack([q0, trajectory.joint_angle])
    theta_dot = np.vstack([np.zeros(NQ), trajectory.joint_velocity])
    z_ref = np.zeros((n + 2, NZ))
    z_ref[:, THETA], z_ref[:, THETA_DOT] = theta, theta_dot
    z_ref[:, MU_DOT] = theta_dot @ S.T
    z_ref[:, MU] = theta @ S.T
    z_ref[-1, MU] = x_goal[MU]              # at t_N: the goal's static stretch (terminal_stretch)
    z_ref[0, NX:] = u_start
    z_ref[1:, NX:] = w_ref
    # velocity setpoints the controller sends with the pending command of tick j (interval j-1)
    v_des = np.vstack([np.zeros(NQ), trajectory.joint_velocity[:n] @ S.T])
    z0 = np.concatenate([x_start, u_start])
    limit = arm.torque_limits_Nm                  # the nominal's commands stay within the motors' limits
    Q, Qf, R = _cost_matrices(dyn, w8)
    # the goal's regulator (steady state at rest there); its cost-to-go ends the finite horizon
    z_goal = np.concatenate([x_goal, u_goal])
    A_goal, B_goal, E_goal = linearise(dyn, z_goal[None], np.zeros((1, NQ)), h)
    beta_goal = belt_stiffness_torque(dyn, z_goal)
    at_rest = np.zeros((1, NQ))
    payload_goal = payload_regressor(arm, z_goal[None, THETA], at_rest, at_rest)[0]
    G_goal = unknowns_input(E_goal[0], beta_goal, payload_goal)
    K_goal, P_goal, L_goal = steady_state_gains(A_goal[0], B_goal[0], G_goal, Q, R, w8, h)
    Qf = Qf + P_goal

    # iLQR (the package's one solver, :mod:`.ilqr`) from the first nominal: the plan's commands under TVLQR
    # gains about the reference itself
    steps = BeltSteps(dyn, v_des, h, limit)
    cost = TrackingCost(Q, R, Qf, z_ref, w_ref)
    solver = ILQR(steps, cost, h, None, ILQROptions(max_iterations=iterations, **BELT_OPTIONS))
    F, L = solver._stage_models(z_ref, w_ref)
    K = solver.backward(F, L, z_ref[-1], w_ref, 0.0)[0][:, :, :NZ]

    def logged(record):
        if log:
            log(f"belt iLQR {record['iteration']}: cost {record['cost']:.6g} (alpha {record['alpha']:g})")

    result = solver.solve(z0, w_ref, logged, K, z_ref[:-1])
    zs, ws, J = result.xs, result.us, result.cost
    history = [result.initial_cost] + [r["cost"] for r in result.history if r["alpha"] > 0]
    # the gains about the final nominal
    A, B, E = linearise(dyn, zs[:-1], v_des, h)
    F, L = solver._stage_models(zs, ws)
    K = solver.backward(F, L, zs[-1], ws, 0.0)[0][:, :, :NZ]       # the policy's dw = K dz (the file's gain: -K)
    beta = belt_stiffness_torque(dyn, zs[:-1])
    theta_ddot = np.diff(zs[:, THETA_DOT], axis=0) / h            # over each interval of the nominal
    payload = payload_regressor(arm, zs[:-1, THETA], zs[:-1, THETA_DOT], theta_ddot)
    unknowns = unknowns_input(E, beta, payload)
    L = kalman_gains(A, unknowns, w8, h)
    transition = np.zeros((n + 1, NX, NE))    # dx at tick k-1 from dz at tick k-2: [A_x, A_p, G]
    transition[1:n, :, :NZ], transition[1:n, :, NZ:] = A[:n - 1, :NX], unknowns[:n - 1]
    transition[n, :, :NZ], transition[n, :, NZ:] = A_goal[0, :NX], G_goal
    gain_x = np.concatenate([-K[:n], -K_goal[None]])
    gain = np.concatenate([gain_x, unknowns_gain(gain_x, dyn, np.vstack([beta[:n], beta_goal]),
                                                 np.vstack([payload[:n], payload_goal]))], axis=2)
    e = zs[1:, THETA] - z_ref[1:, THETA]
    meta = {"weights": w8.as_dict(), "iterations": len(history) - 1, "cost": J, "cost_history": history,
            "K_mu_scale": K_mu_scale, "solve_s": time.perf_counter() - t_start,
            "nominal_rms_error_rad": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
            "nominal_final_error_rad": float(np.linalg.norm(e[-1])),
            "max_command_Nm": float(np.abs(ws[:n]).max()),
            "model": "compliant (theta, theta_dot, mu, mu_dot) + pending command, RK4 x4 per tick",
            "unknowns": "joint torque disturbance and belt stiffness errors (random walks), fed back about "
                        "the rest state they shift to",
            "belt_damping_Nms_rad": dyn.p.belt_damping.tolist()}
    state = np.zeros((n + 1, NE))
    state[:n, :NZ], state[n, :NZ] = zs[:n], z_goal
    return BeltPlan(state=state, command=np.vstack([ws[:n], u_goal]), gain=gain, transition=transition,
                    observer_gain=np.concatenate([L[:n], L_goal[None]]), final_state=zs[n, :NX].copy(), meta=meta)


def with_belt_gains(config, trajectory: Trajectory, weights: BeltWeights | None = None, log=None) -> Trajectory:
    """``trajectory`` with its belt-aware tracking data (``Trajectory.belt``, ``meta.belt``) for the arm of
    ``config``, planned about the feed-forward the daemon sends (the config's model correction included)."""
    from dataclasses import replace

    from ..control.tracking import trajectory_correction

    arm = load_arm(config)
    plan = plan_belt_tracking(arm, trajectory, trajectory_correction(config, arm, trajectory), weights, log=log)
    belt = {"belt_state": plan.state, "belt_command": plan.command, "belt_gain": plan.gain,
            "belt_transition": plan.transition, "belt_observer_gain": plan.observer_gain}
    meta = dict(trajectory.meta)
    meta["belt"] = {**plan.meta, "feedforward_correction": bool(config.control.feedforward_correction)}
    return replace(trajectory, belt=belt, meta=meta)

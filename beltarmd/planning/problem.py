"""The trajectory task (paper §VI-B) and :func:`plan`, which solves it with iLQR into a :class:`Trajectory`.

Initial guess: the naive bang-bang motion (case 1, :mod:`.naive`) with its RNEA torques, rolled out
through the RK4 dynamics under a joint PD law (the config's control.hold_kp/kd) to make it feasible;
from there iLQR finds a lower-cost local minimum than from a gravity-holding start. With torque limits
on, the problem is first solved without them; only if that optimum exceeds a limit does a second,
box-constrained solve start from it (a continuation: starting the box-constrained solver from the
clipped naive torques converges far more slowly). One iteration cap counts both solves.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import BeltarmError
from ..model.arm import Arm
from .cost import QuadraticCost
from .dynamics import ArmDynamics
from .ilqr import ILQR, ILQROptions, ILQRResult
from .integrator import rollout
from .library import Trajectory
from .naive import bang_bang


@dataclass
class Task:
    """Move from q0 to qf (rad), at rest at both ends, in tf (s) with steps of dt (s)."""

    q0: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.6 * np.pi, 0.0, 0.0]))
    qf: np.ndarray = field(default_factory=lambda: np.array([-np.pi, -np.pi / 2, -np.pi / 2, 0.0]))
    tf: float = 0.8
    dt: float = 1e-3

    def __post_init__(self):
        self.q0 = np.asarray(self.q0, dtype=float)
        self.qf = np.asarray(self.qf, dtype=float)
        self.tf, self.dt = float(self.tf), float(self.dt)
        if self.q0.shape != (4,) or self.qf.shape != (4,):
            raise BeltarmError(f"task: q0 and qf need 4 joint angles (rad), got {self.q0.shape} and {self.qf.shape}")
        if not (np.isfinite(self.q0).all() and np.isfinite(self.qf).all()):
            raise BeltarmError("task: q0 and qf must be finite")
        if not (self.tf > 0 and self.dt > 0):
            raise BeltarmError(f"task: tf and dt must be positive, got tf={self.tf} s, dt={self.dt} s")
        n = self.tf / self.dt
        if abs(n - round(n)) > 1e-6 * n or round(n) < 2:
            raise BeltarmError(f"task: tf = {self.tf} s must be a whole number (>= 2) of steps dt = {self.dt} s")

    @property
    def n_intervals(self) -> int:
        return int(round(self.tf / self.dt))

    @property
    def x0(self) -> np.ndarray:
        return np.concatenate([self.q0, np.zeros(4)])

    @property
    def x_goal(self) -> np.ndarray:
        return np.concatenate([self.qf, np.zeros(4)])

    def as_dict(self) -> dict:
        return {"q0": self.q0.tolist(), "qf": self.qf.tolist(), "tf": self.tf, "dt": self.dt}


PAPER_TASK = Task()


def initial_controls(arm: Arm, dyn: ArmDynamics, task: Task, motor_limit=None) -> np.ndarray:
    """Open-loop controls (N, 4) of the naive motion tracked by the config's joint PD hold gains."""
    naive = bang_bang(arm.model, task.q0, task.qf, task.tf, task.dt)
    control = arm.config.control
    # tau = tau_ref + pd (x - x_ref)
    pd = -np.hstack([np.diag(control.hold_kp_Nm_rad), np.diag(control.hold_kd_Nms_rad)])
    gain = pd if dyn.joint_control else arm.transmission.S_inv_T @ pd
    x_ref = np.concatenate([naive.joint_angle, naive.joint_velocity], axis=1)
    _, us = rollout(dyn, task.x0, dyn.controls_from_joint_torques(naive.joint_torque), task.dt,
                    np.broadcast_to(gain, (task.n_intervals,) + gain.shape), x_ref, motor_limit)
    return us


def plan(arm: Arm, task: Task = PAPER_TASK, space: str = "actuation", torque_limits: bool | float = True,
         cost: QuadraticCost | None = None, options: ILQROptions | None = None,
         callback=None) -> tuple[Trajectory, ILQRResult]:
    """Solve the task by iLQR in ``space``; with ``torque_limits`` every |zeta_j| <= the motor's limit (Nm), or
    <= ``torque_limits`` itself when it is a number (Nm, every motor)."""
    for name, q in (("q0", task.q0), ("qf", task.qf)):
        outside = (q < arm.joint_lower_rad) | (q > arm.joint_upper_rad)
        if outside.any():
            j = int(np.argmax(outside))
            raise BeltarmError(f"task: {name}[{j}] = {q[j]:.4g} rad is outside the joint range "
                               f"[{arm.joint_lower_rad[j]}, {arm.joint_upper_rad[j]}] rad (control.joint_*_rad)")
    dyn = ArmDynamics(arm, space)
    cost = cost or QuadraticCost.paper(space, task.x_goal, task.dt)
    if isinstance(torque_limits, bool) or not torque_limits:
        limit = arm.torque_limits_Nm if torque_limits else None
    else:
        limit = np.full(len(arm.torque_limits_Nm), float(torque_limits))
    result = solve_task(dyn, cost, task, initial_controls(arm, dyn, task), limit, options, callback)
    return to_trajectory(arm, dyn, task, cost, result, limit), result


def solve_task(dyn: ArmDynamics, cost: QuadraticCost, task: Task, us_init: np.ndarray, limit=None,
               options: ILQROptions | None = None, callback=None, gains_init=None, xs_init=None) -> ILQRResult:
    """iLQR from ``us_init`` (rolled out under ``gains_init`` about ``xs_init`` when given); with motor
    torque ``limit`` (4,) Nm, the continuation described above. ``options.time_budget_s`` counts both solves."""
    result = ILQR(dyn, cost, task.dt, None, options).solve(task.x0, us_init, callback, gains_init, xs_init)
    if limit is None or (np.abs(dyn.motor_torques(result.us)) <= limit).all():
        return result
    # from the unconstrained optimum, clipped by a rollout under its own feedback
    free = result

    def numbered(record):   # the iterations of both solves counted on
        record["iteration"] += free.iterations
        record["phase"] = "torque limits"
        if callback:
            callback(record)

    options = options or ILQROptions()
    rest = replace(options, max_iterations=max(options.max_iterations - free.iterations, 1),  # one cap for both
                   time_budget_s=None if options.time_budget_s is None else
                   max(options.time_budget_s - free.solve_s, 0.0))
    result = ILQR(dyn, cost, task.dt, limit, rest).solve(task.x0, free.us, numbered, free.gains, free.xs)
    result.iterations += free.iterations
    result.solve_s += free.solve_s
    result.history = free.history + result.history
    result.timings_s = {k: v + free.timings_s[k] for k, v in result.timings_s.items()}
    return result


def to_trajectory(arm: Arm, dyn: ArmDynamics, task: Task, cost: QuadraticCost, result: ILQRResult,
                  limit) -> Trajectory:
    xs, us = result.xs, result.us
    tau = dyn.joint_torques(us)
    zeta = dyn.motor_torques(us)
    if limit is not None:   # the solver clipped in motor space; remove the rounding of S^-T tau
        assert (np.abs(zeta) <= np.asarray(limit) + 1e-9).all()
        zeta = np.clip(zeta, -np.asarray(limit), np.asarray(limit))
    meta = {
        "task": task.as_dict(),
        "space": dyn.space,
        "weights": cost.weights(),
        "cost": result.cost,
        "cost_convention": "sum_k 1/2 (e^T Q e + u^T R u) dt + 1/2 e_N^T Qf e_N, e = x - x_f",
        "iterations": result.iterations,
        "converged": result.converged,
        "solve_s": result.solve_s,
        "final_error": float(np.abs(xs[-1] - task.x_goal).max()),
        "torque_limits_Nm": None if limit is None else np.asarray(limit).tolist(),
        "max_motor_torque_Nm": float(np.abs(zeta).max()),
        "integrator": "rk4_zoh",
        "payload_kg": arm.payload_kg,
        "ee_inertia_scale": arm.ee_inertia_scale,
        "description_hash": arm.config.description_hash,
    }
    time = np.arange(task.n_intervals + 1) * task.dt
    # file convention: u = u_ff + feedback_gain (x_ref - x); the solver's K acts on (x - x_ref)
    return Trajectory(time=time, joint_angle=xs[:, :4].copy(), joint_velocity=xs[:, 4:].copy(),
                      joint_torque=tau, motor_torque=zeta, feedback_gain=-result.gains,
                      gain_space=dyn.space, meta=meta)

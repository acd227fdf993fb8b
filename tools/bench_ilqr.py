"""Benchmark: our iLQR against crocoddyl's FDDP on the paper's task (N = 800, RK4, dt = 1 ms), both spaces.

Both solvers get the same model (ee inertia x the config's factor, 1 kg payload), the same weights and the
same initial guess (our initial controls and their rollout, given to FDDP as feasible); crocoddyl uses its
own stopping rule (th_stop 1e-9), ours the paper's (max |k| < 1e-3). crocoddyl integrates the running cost
by RK4 quadrature over the stages; both solutions are therefore scored with our cost, sum_k l(x_k, u_k) dt
+ l_f(x_N). The actuation space uses a custom crocoddyl actuation model tau = S^T zeta (a Python class, as
crocoddyl has none for a constant matrix on a fixed base). Also reported: FDDP from its default start
(x = x0 at every knot, quasi-static controls).

    .venv/bin/python tools/bench_ilqr.py [--repeat 3] [--space joint actuation] [--profile] [--python-kernels]

Prints per space the median wall times (and the machine's floor: cyclictest on the loop's core and
priority, ``FLOOR_S`` before and after), the time ratio (ours / crocoddyl), the cost ratio and both
iteration counts; --profile adds where our solver's time went; --python-kernels also times our solver with
its Python loops instead of the compiled kernels (``beltarmd.planning.kernels``) in the same run.
"""
from __future__ import annotations

import argparse
import statistics
import time

import crocoddyl
import numpy as np
from bench_loop import cyclictest, merged_floor   # (tools/ is the script's directory)

from beltarmd.daemon.realtime import loop_core
from beltarmd.description.config import load_config
from beltarmd.model.arm import load_arm
from beltarmd.planning import kernels
from beltarmd.planning.cost import QuadraticCost
from beltarmd.planning.dynamics import ArmDynamics
from beltarmd.planning.problem import PAPER_TASK, initial_controls, solve_task

FLOOR_S = 10                # cyclictest before and after the solves


class MotorActuation(crocoddyl.ActuationModelAbstract):
    """tau = S^T zeta: crocoddyl actuation model of the belt transmission (controls are motor torques)."""

    def __init__(self, state, S_T: np.ndarray):
        crocoddyl.ActuationModelAbstract.__init__(self, state, S_T.shape[1])
        self.S_T = S_T
        self.S_inv_T = np.linalg.inv(S_T)

    def calc(self, data, x, u):
        data.tau[:] = self.S_T @ u

    def calcDiff(self, data, x, u):
        data.dtau_du[:, :] = self.S_T

    def commands(self, data, x, tau):
        data.u[:] = self.S_inv_T @ tau


def crocoddyl_problem(arm, space: str, cost: QuadraticCost, task, actuation_models: list):
    state = crocoddyl.StateMultibody(arm.model)
    actuation = (crocoddyl.ActuationModelFull(state) if space == "joint"
                 else MotorActuation(state, arm.transmission.S_T))
    actuation_models.append(actuation)   # keep the Python object alive
    nu = actuation.nu

    def differential(terminal: bool):
        costs = crocoddyl.CostModelSum(state, nu)
        x_res = crocoddyl.ResidualModelState(state, cost.x_goal, nu)
        weights = cost.Qf if terminal else cost.Q
        costs.addCost("state", crocoddyl.CostModelResidual(
            state, crocoddyl.ActivationModelWeightedQuad(weights), x_res), 1.0)
        if not terminal:
            costs.addCost("control", crocoddyl.CostModelResidual(
                state, crocoddyl.ActivationModelWeightedQuad(cost.R), crocoddyl.ResidualModelControl(state, nu)), 1.0)
        return crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation, costs)

    running = crocoddyl.IntegratedActionModelRK(differential(False), crocoddyl.RKType.four, task.dt)
    terminal = crocoddyl.IntegratedActionModelEuler(differential(True), 0.0)
    return crocoddyl.ShootingProblem(task.x0, [running] * task.n_intervals, terminal)


def bench_space(arm, space: str, repeat: int, profile: bool, python_kernels: bool = False) -> None:
    task = PAPER_TASK
    dyn = ArmDynamics(arm, space)
    cost = QuadraticCost.paper(space, task.x_goal, task.dt)
    us0 = initial_controls(arm, dyn, task)
    keep = []
    problem = crocoddyl_problem(arm, space, cost, task, keep)
    xs0 = list(problem.rollout(list(us0)))
    ours, croc, croc_default, python = [], [], [], []
    for _ in range(repeat):
        r = solve_task(dyn, cost, task, us0, arm.torque_limits_Nm)
        ours.append(r)
        if python_kernels:
            saved, kernels._LIB = kernels._LIB, None
            try:
                python.append(solve_task(ArmDynamics(arm, space), cost, task, us0, arm.torque_limits_Nm))
            finally:
                kernels._LIB = saved
        fddp = crocoddyl.SolverFDDP(problem)
        t0 = time.perf_counter()
        fddp.solve(xs0, list(us0), 200, True)
        croc.append((time.perf_counter() - t0, fddp.iter, np.array(fddp.xs), np.array(fddp.us), fddp.cost))
        fddp = crocoddyl.SolverFDDP(problem)
        t0 = time.perf_counter()
        fddp.solve([task.x0] * (task.n_intervals + 1), [us0[0]] * task.n_intervals, 200, False)
        croc_default.append((time.perf_counter() - t0, fddp.iter, np.array(fddp.xs), np.array(fddp.us), fddp.cost))
    t_ours = statistics.median(r.solve_s for r in ours)
    r = ours[-1]
    zeta = dyn.motor_torques(r.us)
    print(f"\n== {space} space (N = {task.n_intervals}, dt = {task.dt} s, RK4, {repeat} runs, medians)")
    print(f"  ours   iLQR : {t_ours:7.3f} s  {r.iterations:4d} iterations  cost {r.cost:.6f}  "
          f"final error {np.abs(r.xs[-1] - task.x_goal).max():.2e}  max|zeta| {np.abs(zeta).max():.3f} Nm")
    for label, runs in (("same start", croc), ("its default start", croc_default)):
        t_c = statistics.median(c[0] for c in runs)
        _, iters, xs, us, own_cost = runs[-1]
        j_c = cost.total(xs, us)
        zeta_c = us if space == "actuation" else arm.transmission.motor_torques(us)
        print(f"  crocoddyl FDDP, {label}: {t_c:7.3f} s  {iters:4d} iterations  cost {j_c:.6f} "
              f"(its own RK4-quadrature cost {own_cost:.6f})  final error {np.abs(xs[-1] - task.x_goal).max():.2e}  "
              f"max|zeta| {np.abs(zeta_c).max():.3f} Nm")
        print(f"    time ratio (ours / crocoddyl) {t_ours / t_c:.3f}   cost ratio {r.cost / j_c:.5f}")
    if python:
        t_py = statistics.median(x.solve_s for x in python)
        p = python[-1]
        print(f"  ours, Python loops: {t_py:7.3f} s  {p.iterations:4d} iterations  cost {p.cost:.6f}   "
              f"compiled / Python {t_ours / t_py:.3f}")
    if profile:
        for label, runs in (("compiled" if kernels.available() else "Python", ours), ("Python", python)):
            if not runs:
                continue
            r = runs[-1]
            per = {k: v / r.iterations * 1e3 for k, v in r.timings_s.items()}
            print(f"  our time per iteration ({label}): " + ", ".join(f"{k} {v:.1f} ms" for k, v in per.items())
                  + f"  (total {r.solve_s / r.iterations * 1e3:.1f} ms)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--space", nargs="+", choices=("joint", "actuation"), default=["joint", "actuation"])
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--python-kernels", action="store_true",
                        help="also our solver with its Python loops (the compiled kernels' reference), same run")
    args = parser.parse_args()
    cfg = load_config()
    arm = load_arm(cfg, ee_inertia_scale=cfg.robot.ee_inertia_scale)
    print(f"crocoddyl {crocoddyl.__version__}; ee_inertia_scale {arm.ee_inertia_scale}, payload {arm.payload_kg} kg")
    core, priority = loop_core(cfg.control.cpu), cfg.control.realtime_priority
    floor_before = cyclictest(FLOOR_S, priority, core)
    for space in args.space:
        bench_space(arm, space, args.repeat, args.profile, args.python_kernels)
    floor = merged_floor([floor_before, cyclictest(FLOOR_S, priority, core)])
    print(f"floor (cyclictest FIFO {priority}, cpu {core}, {FLOOR_S} s before and after): p50 {floor.get('p50_us')} "
          f"p99 {floor.get('p99_us')} max {floor.get('max_us')} us" + (f"; {floor['error']}" if "error" in floor else ""))


if __name__ == "__main__":
    main()

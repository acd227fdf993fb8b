"""beltarm compare: the three cases of Fig. 6 on the paper's task, power and losses in joint and motor space."""
from __future__ import annotations

import sys

import numpy as np

from ..planning.naive import bang_bang
from ..planning.power import plot_power, power_analysis
from ..planning.problem import PAPER_TASK, plan
from .cmd_plan import add_planning_options, load_planning_arm, torque_limits_of
from .common import print_json

CASES = ("naive", "joint_ilqr", "actuation_ilqr")


def add_parser(p):
    add_planning_options(p)
    p.add_argument("--plot", metavar="PNG", help="write the Fig. 6-style figure")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def compare(arm, torque_limits: bool = True, task=PAPER_TASK) -> tuple[dict, dict]:
    """{case: PowerAnalysis} and {case: final error (max |x_N - x_f|)} of the three cases."""
    naive = bang_bang(arm.model, task.q0, task.qf, task.tf, task.dt)
    analyses = {"naive": power_analysis(arm.transmission, naive.time, naive.joint_velocity, naive.joint_torque)}
    x_naive = np.concatenate([naive.joint_angle[-1], naive.joint_velocity[-1]])
    errors = {"naive": float(np.abs(x_naive - task.x_goal).max())}
    for case, space in (("joint_ilqr", "joint"), ("actuation_ilqr", "actuation")):
        traj, _ = plan(arm, task, space, torque_limits)
        analyses[case] = power_analysis(arm.transmission, traj.time, traj.joint_velocity, traj.joint_torque)
        errors[case] = traj.meta["final_error"]
    return analyses, errors


def run(args) -> int:
    arm = load_planning_arm(args)
    analyses, errors = compare(arm, torque_limits_of(args))
    if args.plot:
        plot_power(analyses, args.plot, title="paper task (Fig. 6): power per joint and per motor")
    cases = {c: {**analyses[c].as_dict(), "final_error": errors[c]} for c in CASES}
    if args.json:
        print_json({"cases": cases})
        return 0
    print(f"{'case':16s} {'joint peak W':>13s} {'joint loss J':>13s} {'motor peak W':>13s} "
          f"{'motor loss J':>13s} {'final error':>12s}")
    for c in CASES:
        r = cases[c]
        print(f"{c:16s} {r['joint']['peak_W']:13.1f} {r['joint']['loss_J']:13.2f} {r['motor']['peak_W']:13.1f} "
              f"{r['motor']['loss_J']:13.2f} {r['final_error']:12.2e}")
    if args.plot:
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0

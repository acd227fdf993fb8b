"""beltarm plan: an iLQR trajectory for a point-to-point task (paper §VI-B), optionally saved as .npz."""
from __future__ import annotations

import argparse
import sys

from ..description.config import load_config
from ..model.arm import load_arm
from ..planning.ilqr import ILQROptions
from ..planning.library import save_trajectory
from ..planning.problem import PAPER_TASK, Task, plan
from .common import add_model_options, print_json


def add_planning_options(p) -> None:
    """Model options plus --ee-inertia-scale and --torque-limit (shared with ``beltarm compare``)."""
    add_model_options(p)
    p.add_argument("--ee-inertia-scale", type=float, metavar="F",
                   help="end-effector rotational inertia factor (default: the config's robot.ee_inertia_scale)")
    p.add_argument("--torque-limit", type=torque_limit, default="motors", metavar="NM|motors|off",
                   help="keep every |zeta| within NM, within each motor's configured limit (motors, the default), "
                        "or unlimited (off)")
    p.add_argument("--torque-limits", choices=("on", "off"), dest="torque_limit_switch",
                   help=argparse.SUPPRESS)     # the former spelling: on = --torque-limit motors, off = off


def torque_limit(text: str):
    """--torque-limit's value: "motors", "off" or a positive number of Nm."""
    if text in ("motors", "off"):
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"NM (a number), motors or off, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"a limit in Nm must be > 0, got {text!r}")
    return value


def torque_limits_of(args) -> bool | float:
    """What ``planning.problem.plan`` takes: True (the motors' limits), False (none) or a number (Nm)."""
    if args.torque_limit_switch is not None and args.torque_limit == "motors":
        return args.torque_limit_switch == "on"
    return {"motors": True, "off": False}.get(args.torque_limit, args.torque_limit)


def load_planning_arm(args):
    cfg = load_config(args.config)
    scale = cfg.robot.ee_inertia_scale if args.ee_inertia_scale is None else args.ee_inertia_scale
    return load_arm(cfg, args.urdf, args.payload, ee_inertia_scale=scale, tool_frame=args.tool_frame)


def add_parser(p):
    add_planning_options(p)
    p.add_argument("--space", choices=("joint", "actuation"), default="actuation",
                   help="control space: joint torques tau or motor torques zeta (default: actuation)")
    p.add_argument("--q0", type=float, nargs=4, metavar=("A", "B", "C", "D"), default=PAPER_TASK.q0.tolist(),
                   help="start joint angles (rad), at rest (default: the paper's)")
    p.add_argument("--qf", type=float, nargs=4, metavar=("A", "B", "C", "D"), default=PAPER_TASK.qf.tolist(),
                   help="goal joint angles (rad), at rest (default: the paper's)")
    p.add_argument("--tf", type=float, default=PAPER_TASK.tf, metavar="S", help="duration (s), default 0.8")
    p.add_argument("--dt", type=float, default=PAPER_TASK.dt, metavar="S", help="time step (s), default 0.001")
    p.add_argument("--max-iterations", type=int, default=ILQROptions.max_iterations, metavar="N",
                   help="iteration cap (default 200)")
    p.add_argument("--motor-velocity-margin", type=float, metavar="F",
                   help="keep every |mu_dot| below F x its motor type's velocity range (actuation space; "
                        "beltarmd.planning.velocity_limits), and the joints 0.05 rad inside their ranges")
    p.add_argument("--output", metavar="FILE.npz", help="write the trajectory file (for the daemon's library)")
    p.add_argument("--json", action="store_true", help="end with one JSON line of the solve's figures")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args) -> int:
    arm = load_planning_arm(args)
    task = Task(args.q0, args.qf, args.tf, args.dt)

    def progress(h):
        phase = f"  ({h['phase']})" if "phase" in h else ""
        print(f"iter {h['iteration']:3d}  cost {h['cost']:.6g}  alpha {h['alpha']:.4g}  reg {h['reg']:.1e}  "
              f"max|k| {h['max_step']:.3g}{phase}", file=sys.stderr, flush=True)

    if args.motor_velocity_margin is not None:
        from ..errors import BeltarmError
        from ..planning.velocity_limits import plan_within_velocity
        if args.space != "actuation" or not 0 < args.motor_velocity_margin <= 1:
            raise BeltarmError("--motor-velocity-margin: a fraction in (0, 1], with --space actuation")
        limit = torque_limits_of(args)
        if limit is False:
            raise BeltarmError("--motor-velocity-margin plans within a torque limit: --torque-limit NM or motors, "
                               "not off")
        traj, result = plan_within_velocity(arm, task, None if limit is True else limit, args.motor_velocity_margin,
                                            ILQROptions(max_iterations=args.max_iterations),
                                            None if args.quiet else progress)
    else:
        traj, result = plan(arm, task, args.space, torque_limits_of(args),
                            options=ILQROptions(max_iterations=args.max_iterations),
                            callback=None if args.quiet else progress)
    if args.output:
        path = save_trajectory(args.output, traj)
        if not args.quiet:
            print(f"wrote {path}", file=sys.stderr)
    m = traj.meta
    summary = {"solve_s": result.solve_s, "iterations": result.iterations, "cost": result.cost,
               "final_error": m["final_error"], "max_motor_torque_Nm": m["max_motor_torque_Nm"],
               "converged": result.converged}
    if args.json:
        print_json(summary)
    else:
        print(f"{args.space}-space iLQR: cost {result.cost:.6g}, {result.iterations} iterations "
              f"({'converged' if result.converged else 'NOT converged'}) in {result.solve_s:.2f} s; "
              f"final error {m['final_error']:.2e}, max |zeta| {m['max_motor_torque_Nm']:.3f} Nm")
    if not result.converged:
        print(f"warning: not converged within {args.max_iterations} iterations", file=sys.stderr)
    return 0

"""beltarm fmu: build the plant FMU (FMI 2.0 Co-Simulation) or replay a trajectory on it open loop."""
from __future__ import annotations

import numpy as np

from ..errors import BeltarmError
from .common import add_model_options, print_json


def add_parser(p):
    sub = p.add_subparsers(dest="fmu_command", required=True, metavar="{build,simulate}")
    build = sub.add_parser("build", help="compile fmu/*.c for this arm and zip the FMU",
                           description="compile fmu/*.c for this arm description and zip an FMI 2.0 CS FMU")
    add_model_options(build)
    build.add_argument("--output", required=True, metavar="FILE.fmu")
    build.add_argument("--json", action="store_true")
    build.set_defaults(fmu_run=run_build)

    sim = sub.add_parser("simulate", help="replay a trajectory's motor torques open loop (or a rest state)",
                         description="replay a trajectory's motor torques open loop on the FMU (or simulate "
                                     "a rest state) and report the final state and the difference to the plan")
    sim.add_argument("fmu", metavar="FILE.fmu")
    sim.add_argument("--trajectory", metavar="FILE.npz")
    sim.add_argument("--seconds", type=float, metavar="S",
                     help="simulated time (default: the trajectory's duration, 1 s for a rest state)")
    sim.add_argument("--plot", metavar="PNG")
    sim.add_argument("--json", action="store_true")
    sim.set_defaults(fmu_run=run_simulate)


def run(args) -> int:
    return args.fmu_run(args)


def run_build(args) -> int:
    from ..plant import build_fmu

    path = build_fmu(args.config, urdf=args.urdf, payload_kg=args.payload, output=args.output,
                     tool_frame=args.tool_frame)
    if args.json:
        print_json({"fmu": str(path), "bytes": path.stat().st_size})
    else:
        print(f"built {path} ({path.stat().st_size} bytes)")
    return 0


def run_simulate(args) -> int:
    from ..planning.library import load_trajectory
    from ..plant.replay import plot_replay, replay

    trajectory = load_trajectory(args.trajectory) if args.trajectory else None
    if args.seconds is not None and not (np.isfinite(args.seconds) and args.seconds > 0):
        raise BeltarmError(f"--seconds {args.seconds}: expected a duration > 0 s")
    result = replay(args.fmu, trajectory, args.seconds)
    if args.plot:
        plot_replay(result, args.plot)
    error = result.joint_angle_error
    report = {
        "fmu": args.fmu, "trajectory": args.trajectory, "seconds": float(result.time[-1]),
        "steps": len(result.time) - 1, "wall_s": result.wall_s,
        "final": result.final,
        "plan_difference_rad": None if error is None else {
            "final": error[-1], "max_abs": np.abs(error).max(axis=0)},
    }
    if args.json:
        print_json(report)
        return 0
    kind = f"trajectory {args.trajectory} (open loop: its motor torques, no feedback)" if args.trajectory \
        else "rest state"
    print(f"{kind}: {report['seconds']:.3f} s in {report['steps']} steps ({result.wall_s:.3f} s wall)")
    for name, values in result.final.items():
        print(f"  {name:15s} {np.array2string(np.atleast_1d(values), precision=5, suppress_small=True)}")
    if error is not None:
        print(f"  theta - plan at the end (rad): {np.array2string(error[-1], precision=5)}")
        print(f"  max |theta - plan| (rad):      {np.array2string(np.abs(error).max(axis=0), precision=5)}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0

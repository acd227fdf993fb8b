"""beltarm belt-gains: add the belt-aware tracking gains (``--feedback belt_lqr``) to trajectory files.

For each trajectory: iLQR on the compliant model with the one-tick command delay about its planned motion
(``beltarmd.planning.belt_lqr``), then the time-varying LQR gains and Kalman-observer gains along the
result, written into the file as its ``belt_*`` fields (the rest of the file is kept).

The trajectories are solved as Dask tasks, one each (``beltarmd.cli.dask_tasks``: ``--workers N`` local
processes, default the machine's cores, or ``--scheduler ADDR``), read and written here. Solved in this
process (one trajectory, or ``--workers 1``) each iLQR iteration is logged on stderr; on workers a progress
bar instead (``--quiet``: neither).
"""
from __future__ import annotations

import sys

from . import dask_tasks
from .common import print_json


def add_parser(p):
    p.add_argument("trajectories", nargs="+", metavar="NAME_OR_FILE",
                   help="trajectory names in the config's library, or .npz files")
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--output", metavar="FILE.npz", help="write here instead of in place (one trajectory only)")
    dask_tasks.add_options(p)
    p.add_argument("--json", action="store_true", help="one JSON line per trajectory")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def solve(config_path: str, trajectory, log: bool):
    """The task: ``trajectory`` with its belt gains (module level: picklable)."""
    from ..description.config import load_config
    from ..planning.belt_lqr import with_belt_gains
    return with_belt_gains(load_config(config_path), trajectory,
                           log=(lambda line: print(line, file=sys.stderr)) if log else None)


def run(args) -> int:
    from ..description.config import load_config
    from ..errors import BeltarmError
    from ..planning.library import TrajectoryLibrary, save_trajectory

    if args.output and len(args.trajectories) != 1:
        raise BeltarmError("--output: give exactly one trajectory")
    config = load_config(args.config)
    library = TrajectoryLibrary(config=config)
    here = dask_tasks.runs_here(args.workers, args.scheduler, len(args.trajectories))
    calls = [(str(config.path), library.load_local(name, belt=False), here and not args.quiet)
             for name in args.trajectories]
    solved = dask_tasks.map_calls(solve, calls, args.workers, args.scheduler, progress=not args.quiet)
    for name, trajectory in zip(args.trajectories, solved):
        path = save_trajectory(args.output or library.local_path(name), trajectory)
        meta = trajectory.meta["belt"]
        figures = {"trajectory": str(path), "iterations": meta["iterations"], "solve_s": meta["solve_s"],
                   "nominal_rms_error_rad": meta["nominal_rms_error_rad"],
                   "nominal_final_error_rad": meta["nominal_final_error_rad"],
                   "max_command_Nm": meta["max_command_Nm"]}
        if args.json:
            print_json(figures)
        else:
            print(f"{path}: belt gains in {meta['solve_s']:.1f} s ({meta['iterations']} iLQR iterations); nominal "
                  f"rms {meta['nominal_rms_error_rad'] * 1e3:.3f} mrad, final {meta['nominal_final_error_rad'] * 1e3:.3f}"
                  f" mrad, max |zeta| {meta['max_command_Nm']:.2f} Nm")
    return 0

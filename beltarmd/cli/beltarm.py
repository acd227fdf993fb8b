"""``beltarm``: offline analysis and planning. Each sub-command lives in its own module under
``beltarmd.cli`` with ``add_parser(subparsers)`` and ``run(args) -> int``."""
from __future__ import annotations

import argparse
import importlib
import sys

from .common import user_errors

# name -> module (imported only when that command runs, so one command's imports don't slow another)
COMMANDS = {
    "transmission": ("cmd_transmission", "structure matrix, gear ratios and stiffness"),
    "vibration-modes": ("cmd_vibration_modes", "the compliant arm's vibration modes over random poses (Fig. 5)"),
    "plan": ("cmd_plan", "iLQR trajectory in joint or actuation space"),
    "compare": ("cmd_compare", "the three cases of Fig. 6: power and losses"),
    "belt-gains": ("cmd_belt_gains", "belt-aware TVLQR gains (compliant model, one-tick delay) into trajectory files"),
    "fmu": ("cmd_fmu", "build or simulate the plant FMU"),
    "sim": ("cmd_sim", "simulated motors on CAN with the FMU plant"),
    "cosim": ("cmd_cosim", "lock-step co-simulation of the controller against the FMU"),
    "plot": ("cmd_plot", "plot a recorded run (.mcap) or a trajectory (.npz)"),
    "sweep": ("cmd_sweep", "belt-gain weight variants x perturbed plants x trajectories, lock-step, as Dask tasks"),
    "view": ("cmd_view", "the running arm in Foxglove (live WebSocket, MCAP) and /joint_states for ROS 2"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (its options are parsed in full)."""
    parser = argparse.ArgumentParser(prog="beltarm", description="beltarm: offline analysis and planning")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            mod = importlib.import_module(f"beltarmd.cli.{module}")
            mod.add_parser(p)
            p.set_defaults(run=mod.run)
    return parser


@user_errors
def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    return args.run(args) or 0


if __name__ == "__main__":
    sys.exit(main())

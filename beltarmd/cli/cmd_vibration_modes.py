"""beltarm vibration-modes: eigenfrequencies of the compliant arm over random poses (Fig. 5)."""
from __future__ import annotations

from ..errors import BeltarmError
from ..model.arm import load_arm
from ..model.vibration_modes import modal_analysis, plot_modes
from .common import add_model_options, print_json


def add_parser(p):
    add_model_options(p)
    p.add_argument("--samples", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", metavar="PNG", help="write a Fig. 5 style plot")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    if args.samples < 1:
        raise BeltarmError(f"--samples: expected a positive integer, got {args.samples}")
    arm = load_arm(args.config, urdf=args.urdf, payload_kg=args.payload, tool_frame=args.tool_frame)
    result = modal_analysis(arm, samples=args.samples, seed=args.seed)
    if args.plot:
        plot_modes(result, args.plot)
    if args.json:
        print_json({"samples": args.samples, "min_hz": result.min_hz, "max_hz": result.max_hz,
                    "seconds": result.seconds})
        return 0
    print(f"{args.samples} poses in {result.seconds:.3f} s (payload {arm.payload_kg} kg)")
    for k, (lo, hi) in enumerate(zip(result.min_hz, result.max_hz)):
        print(f"  mode {k + 1}: {lo:7.2f} .. {hi:7.2f} Hz")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0

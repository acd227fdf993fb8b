"""beltarm cosim: the full controller, tick by tick, against the plant FMU, as fast as the machine allows.

The daemon's own loop and controller with the CAN codec in the path (``beltarmd.plant.cosim``), in lock-step
with the simulated motors and the FMU: enable, hold, run the trajectory (approach + tracking), hold, disable.
Reports the tracking error against the plant's truth, motor torques, QP activity (ticks with a torque
limit active) and the real-time factor (simulated time / wall time). For tuning gains offline (edit the
config's ``control`` section, run again) and for regression tests.
"""
from __future__ import annotations

from ..control import FEEDBACKS
from ..errors import BeltarmError
from .common import print_json

DEFAULT_TRAJECTORY = "paper_actuation"


def add_parser(p):
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--trajectory", default=DEFAULT_TRAJECTORY, metavar="FILE.npz",
                   help=f"trajectory file, or a name in the config's library (default: {DEFAULT_TRAJECTORY})")
    p.add_argument("--seconds", type=float, metavar="S",
                   help="stop after this much simulated time (default: when the run is over and held)")
    p.add_argument("--feedback", choices=FEEDBACKS,
                   help="tracking feedback (default: the config's control.tracking_feedback)")
    p.add_argument("--fmu", metavar="FILE", help="plant FMU (default: built from the config)")
    p.add_argument("--start", choices=("trajectory", "config"), default="trajectory",
                   help="the plant starts at the trajectory's first pose (default) or at sim.initial_joint_angles_rad")
    p.add_argument("--plot", metavar="PNG", help="plot the run (as `beltarm plot`)")
    p.add_argument("--record", metavar="FILE.mcap", help="record the run as the daemon does (`beltarm plot` reads it)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    p.epilog = "Exit status: 0 the run did what was asked, 1 it aborted or faulted, 2 bad input."


def run(args) -> int:
    from ..plant.cosim import cosimulate
    from ..description.config import load_config
    from ..planning.library import TrajectoryLibrary

    if args.seconds is not None and not args.seconds > 0:
        raise BeltarmError(f"--seconds: expected a positive duration, got {args.seconds}")
    config = load_config(args.config)
    trajectory = TrajectoryLibrary(config=config).load_local(args.trajectory)
    result = cosimulate(config, trajectory, name=args.trajectory, fmu_path=args.fmu, seconds=args.seconds,
                        start_at_trajectory=args.start == "trajectory", feedback=args.feedback, record=args.record)
    summary = result.summary()
    if args.plot:
        from .cmd_plot import plot_run, run_from_cosim
        plot_run(run_from_cosim(result, config, title=f"beltarm cosim: {args.trajectory}"), args.plot)
    if args.json:
        print_json(summary)
    else:
        _print_summary(args.trajectory, summary)
    return 0 if completed(summary, args.seconds) else 1


def completed(summary: dict, seconds: float | None) -> bool:
    """Whether the run did what was asked: the trajectory done without a fault (with ``--seconds``, no
    abort and no fault within them)."""
    if summary["faults"] or summary["goal_state"] in ("aborted", "not_reached"):
        return False
    return summary["goal_state"] == "done" or seconds is not None


def _print_summary(name: str, s: dict) -> None:
    if "rms_error_rad" in s:
        print(f"{name}: tracking error vs the plant's truth rms {s['rms_error_rad'] * 1e3:.2f} mrad, "
              f"final {s['final_error_rad'] * 1e3:.2f} mrad, max {s['max_error_rad'] * 1e3:.2f} mrad "
              f"({s['ticks']} ticks, feedback {s['feedback']})")
        print(f"residual vibration {s['residual_vibration_rad'] * 1e3:.3f} mrad (peak deviation from the goal "
              f"0.1-0.5 s after the end)")
        print(f"motor torques: max |zeta| {s['max_motor_torque_Nm']:.3f} Nm while tracking, "
              f"{s['max_motor_torque_session_Nm']:.3f} Nm in the session")
    else:
        print(f"{name}: the run did not finish (goal {s['goal_state'] or 'not started'}"
              f"{': ' + s['goal_reason'] if s['goal_reason'] else ''}; {s['simulated_s']:.3f} s simulated)")
    print(f"QP: limit active in {s.get('qp_active_ticks', 0)} tracking ticks, {s['qp_active_ticks_session']} of "
          f"{s['session_ticks']} session ticks; {s['qp_failed_solves']} failed solves")
    print(f"real-time factor {s['real_time_factor']:.2f} ({s['simulated_s']:.3f} s simulated in {s['wall_s']:.3f} s; "
          f"compute p50 {s['compute_p50_us']:.0f} us, p99 {s['compute_p99_us']:.0f} us)")
    if s["faults"]:
        print(f"faults: {'; '.join(s['faults'])}")

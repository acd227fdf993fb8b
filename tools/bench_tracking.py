"""Tracking a library trajectory on the compliant plant: the daemon's law beside its baselines.

    .venv/bin/python tools/bench_tracking.py [--config FILE] [--trajectory NAME_OR_FILE] [--json]

Each case is one lock-step co-simulation (``beltarmd.plant.cosim``: the daemon's loop, CAN codec, the
simulated motors and the plant FMU with its belts; deterministic, errors against the plant's true joint
angles):

=================  ===========================================================================
case               TRACKING law
=================  ===========================================================================
``ff+pd``          u_ff (+ model correction) + the hold PD gains   (the default law)
``ff+ilqr``        u_ff (+ model correction) + the trajectory's iLQR gains
``ff-only``        u_ff (+ model correction), no feedback
``ff-only-raw``    the file's u_ff alone (no model correction, no feedback)
``pd-only``        the hold PD gains + gravity compensation, no u_ff
=================  ===========================================================================

Goal (issue 6): rms <= 5 mrad, final <= 2 mrad, every |zeta| <= 6 Nm. Errors are Euclidean norms over
the four joints (rms over the trajectory's 801 samples; final at t_f).
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from beltarmd.plant.cosim import cosimulate  # noqa: E402
from beltarmd.description.config import ArmConfig, load_config  # noqa: E402
from beltarmd.planning.library import TrajectoryLibrary  # noqa: E402

CASES = {
    "ff+pd": {"tracking_feedback": "pd"},
    "ff+ilqr": {"tracking_feedback": "ilqr"},
    "ff-only": {"tracking_feedback": "none"},
    "ff-only-raw": {"tracking_feedback": "none", "feedforward_correction": False},
    "pd-only": {"tracking_feedback": "pd", "tracking_feedforward": False, "feedforward_correction": False},
}


def with_control(config: ArmConfig, **control) -> ArmConfig:
    data = copy.deepcopy(config.data)
    data["control"].update(control)
    return ArmConfig(config.path, data, config.description_hash)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config")
    p.add_argument("--trajectory", default="paper_actuation")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ", ".join(CASES))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    config = load_config(args.config)
    trajectory = TrajectoryLibrary(config=config).load(args.trajectory)
    rows = {}
    for name in args.cases.split(","):
        result = cosimulate(with_control(config, **CASES[name]), trajectory, name=args.trajectory)
        r = result.report
        rows[name] = {"rms_error_mrad": r.get("rms_error_rad", float("nan")) * 1e3,
                      "final_error_mrad": r.get("final_error_rad", float("nan")) * 1e3,
                      "max_error_mrad": r.get("max_error_rad", float("nan")) * 1e3,
                      "max_motor_torque_Nm": r.get("max_motor_torque_Nm", float("nan")),
                      "qp_active_ticks": r.get("qp_active_ticks"), "truth": r.get("truth"),
                      "goal_state": result.goal_state, "reason": result.goal_reason, "faults": result.faults}
        if not args.json:
            row = rows[name]
            print(f"{name:<12} rms {row['rms_error_mrad']:7.2f} mrad  final {row['final_error_mrad']:7.2f} mrad  "
                  f"max {row['max_error_mrad']:7.2f} mrad  max|zeta| {row['max_motor_torque_Nm']:5.2f} Nm  "
                  f"limit active {row['qp_active_ticks']} ticks  {row['goal_state']}"
                  f"{' (' + row['reason'] + ')' if row['reason'] else ''}"
                  f"{'  faults: ' + '; '.join(row['faults']) if row['faults'] else ''}", flush=True)
    if args.json:
        print(json.dumps({"trajectory": args.trajectory, "config": str(config.path), "cases": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

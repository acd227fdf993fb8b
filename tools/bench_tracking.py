"""Tracking a library trajectory on the compliant plant: the daemon's law beside its baselines.

    .venv/bin/python tools/bench_tracking.py [--config FILE] [--trajectory NAME_OR_FILE[,NAME...]]
        [--cases ff+belt_lqr,ff+pd,...] [--robustness] [--belt-weights JSON] [--daemon | --as-daemon] [--json]

Each case is one lock-step co-simulation (``beltarmd.plant.cosim``: the daemon's loop, CAN codec, the
simulated motors and the plant FMU with its belts; deterministic, errors against the plant's true joint
angles):

=================  ===========================================================================
case               TRACKING law
=================  ===========================================================================
``ff+belt_lqr``    the file's belt-aware TVLQR gains + Kalman observer about its compliant nominal
                   (``beltarm belt-gains``; a file without them falls back to ff+pd)
``ff+pd``          u_ff (+ model correction) + the hold PD gains
``ff+ilqr``        u_ff (+ model correction) + the trajectory's (rigid) iLQR gains
``ff-only``        u_ff (+ model correction), no feedback
``ff-only-raw``    the file's u_ff alone (no model correction, no feedback)
``pd-only``        the hold PD gains + gravity compensation, no u_ff
=================  ===========================================================================

Columns: rms, final and max of the Euclidean joint error (mrad) over the trajectory's samples; the
residual vibration (peak deviation from the goal 0.1-0.5 s after the end, mrad); max |zeta| (Nm);
the motors' energy: positive mechanical work sum max(zeta mu_dot, 0) dt and sum zeta^2 dt (the copper
loss up to the motor constant) over the tracked samples.

``--robustness``: the plant FMU rebuilt with K_mu x 0.8 and x 1.2 and with 0.8 and 1.2 kg payload
(``beltarm fmu build --config OVERRIDE.yaml``, into build/fmu/robustness/) while the controller keeps the
nominal model; each perturbed plant runs the cases given (default ff+belt_lqr, ff+pd).

``--belt-weights '{"theta_dot": 5.0}'``: lock-step with the belt gains rebuilt in memory with these
``beltarmd.planning.belt_lqr.BeltWeights`` overrides (the files stay as they are): how the weights were
chosen (docs/design.md section 8).

``--daemon``: the same trajectories through the real-time daemon (``beltarmd``, the embedded default:
simulated motors + FMU, real-time loop) instead of lock-step: enable, ``run --feedback``, wait, disable,
per case; its figures come from the state stream against the plant's truth (``sim/truth``, each state
matched with the truth of its own time): rms and max over the TRACKING ticks, the final error at the last
one, the residual 0.1-0.5 s after. (The run report itself has no truth in the daemon: the simulated arm is
another process, as the real one is.) Timing matters there: run it on a quiet machine.

``--as-daemon``: lock-step, measured as ``--daemon`` measures: from the simulator's start pose (an
approach first), errors over every TRACKING tick, the truth of tick k+1 against the reference of tick k;
the real-time figures' ideal-host counterpart.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from beltarmd.control.operating_modes import Mode  # noqa: E402
from beltarmd.description.config import ArmConfig, load_config  # noqa: E402
from beltarmd.planning.library import TrajectoryLibrary  # noqa: E402
from beltarmd.plant.cosim import cosimulate  # noqa: E402
from beltarmd.sim.truth import (RESIDUAL_WINDOW_S, residual_against_truth, tracking_against_truth,  # noqa: E402
                                truth_of_states)
from bench_goals import Recorder  # noqa: E402  (tools/ is the script's directory)
from bench_loop import free_endpoint, stop_daemon  # noqa: E402

CASES = {
    "ff+belt_lqr": {"tracking_feedback": "belt_lqr"},
    "ff+pd": {"tracking_feedback": "pd"},
    "ff+ilqr": {"tracking_feedback": "ilqr"},
    "ff-only": {"tracking_feedback": "none"},
    "ff-only-raw": {"tracking_feedback": "none", "feedforward_correction": False},
    "pd-only": {"tracking_feedback": "pd", "tracking_feedforward": False, "feedforward_correction": False},
}
PERTURBATIONS = {"K_mu x0.8": ("K_mu", 0.8), "K_mu x1.2": ("K_mu", 1.2),
                 "payload 0.8 kg": ("payload", 0.8), "payload 1.2 kg": ("payload", 1.2)}


def with_control(config: ArmConfig, **control) -> ArmConfig:
    return load_config(config.path, overrides={"control": control})


def perturbed_fmu(config: ArmConfig, what: str, factor: float, directory: Path) -> Path:
    """The plant FMU with K_mu scaled (every belt's kappa x factor) or another payload (kg): ``beltarm
    sweep``'s plant builder (an override of the config file, `beltarm fmu build --config OVERRIDE.yaml`)."""
    from beltarmd.cli.cmd_sweep import build_plant
    directory.mkdir(parents=True, exist_ok=True)
    return Path(build_plant(config.path, what, factor, str(directory)))


def energy(log, dt: float) -> dict:
    track = log.mode == Mode.TRACKING
    zeta, mu_dot = log.motor_torque_cmd[track], log.motor_velocity[track]
    return {"work_J": float(np.maximum(zeta * mu_dot, 0.0).sum() * dt),
            "zeta_sq_Nm2s": float((zeta * zeta).sum() * dt)}


def lockstep_row(config, trajectory, name, case, fmu=None, as_daemon: bool = False) -> dict:
    result = cosimulate(with_control(config, **CASES[case]), trajectory, name=name, fmu_path=fmu,
                        start_at_trajectory=not as_daemon)
    r, s = result.report, result.summary()
    nan = float("nan")
    if as_daemon:                  # daemon_figures' measure on the lock-step log
        log = result.log
        track = np.flatnonzero(log.mode == Mode.TRACKING)
        err = np.linalg.norm(log.joint_angle_true[track[1:]] - log.joint_angle_ref[track[:-1]], axis=1)
        r = {**r, "rms_error_rad": float(np.sqrt(np.mean(err ** 2))) if len(err) else nan,
             "max_error_rad": float(err.max()) if len(err) else nan,
             "final_error_rad": float(np.linalg.norm(log.joint_angle_true[track[-1]] - trajectory.joint_angle[-1]))
             if len(track) else nan}
    return {"rms_error_mrad": r.get("rms_error_rad", nan) * 1e3, "final_error_mrad": r.get("final_error_rad", nan) * 1e3,
            "max_error_mrad": r.get("max_error_rad", nan) * 1e3,
            "residual_vibration_mrad": s["residual_vibration_rad"] * 1e3,
            "max_motor_torque_Nm": r.get("max_motor_torque_Nm", nan), "qp_active_ticks": r.get("qp_active_ticks"),
            "feedback": r.get("feedback"), "note": r.get("feedback_note"), "truth": r.get("truth"),
            **energy(result.log, 1.0 / config.control.rate_hz),
            "goal_state": result.goal_state, "reason": result.goal_reason, "faults": result.faults}


def daemon_figures(rec, goal: dict, goal_angle) -> dict:
    """A run through the daemon against the plant's truth: rms, max and final error over its TRACKING ticks
    (the reference each tick used against the truth of its time, ``tracking_against_truth``: norms over the
    joints, as the run report), residual vibration after the end (``residual_against_truth``)."""
    states, truth = rec.window(0.0, float("inf"))
    tracking = states[(states["goal_id"] == goal["id"] & 0xFFFF) & (states["mode"] == int(Mode.TRACKING))] \
        if "id" in goal else states[:0]                  # no id: refused
    if not len(tracking):
        return {"rms_error_mrad": float("nan"), "final_error_mrad": float("nan"), "max_error_mrad": float("nan"),
                "residual_vibration_mrad": float("nan")}
    t = tracking_against_truth(tracking, truth)
    final = truth_of_states(tracking[-1:], truth)["joint_angle"][0]
    return {"rms_error_mrad": 1e3 * t["rms_rad"], "max_error_mrad": 1e3 * t["max_rad"],
            "note": f"{t['unmatched']} of {t['n']} ticks with a reply missing (aligned by tick)" if t["unmatched"] else None,
            "overruns": int(tracking["overruns"][-1]) - int(tracking["overruns"][0]),   # deadlines missed in the run
            "final_error_mrad": 1e3 * float(np.linalg.norm(final - goal_angle)),
            "residual_vibration_mrad": 1e3 * residual_against_truth(truth, int(tracking["stamp_ns"][-1]) * 1e-9,
                                                                    goal_angle)}


def daemon_rows(config_path, names, cases) -> dict:
    """Each (trajectory, case) through one real-time daemon (the embedded default), against the plant's truth."""
    from beltarmd.client import Client
    config = load_config(config_path)

    endpoint = free_endpoint()
    args = [str(Path(sys.executable).parent / "beltarmd"), "--listen", endpoint]
    if config_path:
        args += ["--config", str(config_path)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = {}
    try:
        end = time.monotonic() + 60
        while True:                              # until it listens
            try:
                client = Client(endpoint, timeout_s=5.0, raise_refused=False)
                client.status()                  # the queryables come a moment after the listener
                break
            except Exception:
                if time.monotonic() > end or proc.poll() is not None:
                    raise RuntimeError("beltarmd did not come up within 60 s") from None
                time.sleep(0.5)
        with client:
            rec = Recorder(client, config.arm_id)
            library = TrajectoryLibrary(config=config)
            for name in names:
                goal_angle = library.load(name).joint_angle[-1]
                for case in cases:
                    control = CASES[case]
                    end = time.monotonic() + 30.0      # refused until every motor answered validly a while
                    while client.status()["mode"] != "HOLD" and time.monotonic() < end:
                        client.enable()
                        time.sleep(0.2)
                    rec.clear()
                    goal = client.run(name, wait=True, feedback=control["tracking_feedback"],
                                      feedforward=control.get("tracking_feedforward"))
                    time.sleep(RESIDUAL_WINDOW_S[1] + 0.1)          # the residual's window after the end
                    rep = goal.get("report") or {}
                    rows[f"{name} {case}"] = {**daemon_figures(rec, goal, goal_angle),
                                              "max_motor_torque_Nm": rep.get("max_motor_torque_Nm", float("nan")),
                                              "feedback": rep.get("feedback"), "goal_state": goal.get("state"),
                                              "reason": goal.get("reason") or (None if "id" in goal else
                                                                               f"refused: {goal}")}
                    time.sleep(0.2)
            client.disable()
    finally:
        stop_daemon(proc)
    return rows


def _print(label: str, row: dict) -> None:
    def f(key, width=7, digits=2):
        v = row.get(key)
        return f"{'-':>{width}}" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:{width}.{digits}f}"
    extra = "" if "work_J" not in row else f"  work {f('work_J', 6)} J  zeta^2 {f('zeta_sq_Nm2s', 6)} Nm^2s"
    print(f"{label:<44} rms {f('rms_error_mrad')}  final {f('final_error_mrad')}  max {f('max_error_mrad')}  "
          f"resid {f('residual_vibration_mrad', 6, 3)} mrad  max|zeta| {f('max_motor_torque_Nm', 5)} Nm{extra}  "
          f"{row['goal_state']}{' (' + row['reason'] + ')' if row.get('reason') else ''}"
          f"{'  [' + row['note'] + ']' if row.get('note') else ''}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config")
    p.add_argument("--trajectory", default="paper_actuation", help="comma-separated names or files")
    p.add_argument("--cases", default=None, help="comma-separated subset of " + ", ".join(CASES)
                   + " (default: all; with --robustness or --daemon: ff+belt_lqr,ff+pd)")
    p.add_argument("--robustness", action="store_true", help="perturbed plants (K_mu x0.8/1.2, payload 0.8/1.2 kg)")
    p.add_argument("--belt-weights", metavar="JSON", help="BeltWeights overrides: the belt gains rebuilt in memory")
    p.add_argument("--daemon", action="store_true", help="through the real-time daemon instead of lock-step")
    p.add_argument("--as-daemon", action="store_true",
                   help="lock-step measured as --daemon measures (from the start pose, approach included)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    config = load_config(args.config)
    names = args.trajectory.split(",")
    cases = (args.cases or ("ff+belt_lqr,ff+pd" if args.robustness or args.daemon else ",".join(CASES))).split(",")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        p.error(f"unknown case(s) {unknown}; choose from {list(CASES)}")
    library = TrajectoryLibrary(config=config)
    rows = {}
    if args.daemon and args.belt_weights:
        p.error("--belt-weights: lock-step only (the daemon tracks with its library's files)")
    if args.daemon:
        rows = daemon_rows(args.config, names, cases)
        if not args.json:
            for label, row in rows.items():
                _print(label, row)
    else:
        plants = {"nominal": None}
        if args.robustness:
            directory = REPO / "build" / "fmu" / "robustness"
            plants.update({label: perturbed_fmu(config, what, factor, directory)
                           for label, (what, factor) in PERTURBATIONS.items()})
        weights = None
        if args.belt_weights:
            from beltarmd.planning.belt_lqr import BeltWeights, with_belt_gains
            try:
                weights = BeltWeights(**json.loads(args.belt_weights))
            except (ValueError, TypeError) as exc:
                p.error(f"--belt-weights: {exc}")
        for name in names:
            trajectory = library.load(name) if weights is None else \
                with_belt_gains(config, library.load(name, belt=False), weights)
            for plant, fmu in plants.items():
                for case in cases:
                    label = f"{name} {case}" + (f" [{plant}]" if args.robustness else "")
                    rows[label] = lockstep_row(config, trajectory, name, case, fmu, as_daemon=args.as_daemon)
                    if not args.json:
                        _print(label, rows[label])
    if args.json:
        print(json.dumps({"trajectories": names, "config": str(config.path),
                          "mode": "daemon" if args.daemon else "lock-step", "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

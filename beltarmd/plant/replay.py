"""Open-loop replay of a planned trajectory's motor torques on the plant FMU (or a rest state)."""
from __future__ import annotations

import re
import time
import zipfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BeltarmError
from ..planning.library import Trajectory
from .runner import PlantFMU
from .validation import pose_parameters

from ..joints import N_JOINTS
REST_STEP_S = 1e-3
OUTPUT_GROUPS = ("joint_angle", "joint_velocity", "motor_angle", "motor_velocity", "belt_torque")


OPEN_LOOP_TITLE = "OPEN LOOP: the plan's motor torques replayed on the plant FMU, no feedback"
OPEN_LOOP_NOTE = ("Without feedback the compliant plant drifts from the plan (the planner's model is rigid, with "
                  "the end-effector inertia raised tenfold, and has no rotors); closed loop: `beltarm cosim`.")


@dataclass
class Replay:
    time: np.ndarray                  # (K+1,) s
    outputs: dict[str, np.ndarray]    # group -> (K+1, 4); "total_energy" -> (K+1,)
    plan_joint_angle: np.ndarray | None  # (K+1, 4) rad, the plan on the same grid (None for a rest state)
    wall_s: float

    @property
    def final(self) -> dict:
        return {name: values[-1] for name, values in self.outputs.items()}

    @property
    def joint_angle_error(self) -> np.ndarray | None:
        """theta_fmu - theta_plan (K+1, 4) rad."""
        if self.plan_joint_angle is None:
            return None
        return self.outputs["joint_angle"] - self.plan_joint_angle


def fmu_description_hash(path: str | Path) -> str | None:
    """The arm description hash the FMU was built from (from its modelDescription's description)."""
    try:
        with zipfile.ZipFile(path) as fmu:
            text = ET.fromstring(fmu.read("modelDescription.xml")).get("description", "")
    except FileNotFoundError:
        raise BeltarmError(f"{path}: no such FMU") from None
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError) as exc:
        raise BeltarmError(f"{path}: not a readable FMU ({exc})") from None
    match = re.search(r"description_hash ([0-9a-f]{64})", text)
    return match.group(1) if match else None


def replay(fmu_path: str | Path, trajectory: Trajectory | None = None, seconds: float | None = None,
           parameters: dict | None = None) -> Replay:
    """Step the FMU with the trajectory's motor torques (zero-order hold on its grid, the last one held
    past its end) from its initial state; without a trajectory, from rest at theta = 0 with zero torque.

    ``seconds`` defaults to the trajectory's duration (1 s for a rest state).
    """
    if trajectory is not None and trajectory.meta.get("description_hash") not in (None, fmu_description_hash(fmu_path)):
        raise BeltarmError(f"{fmu_path}: built for another arm description than the trajectory was planned for "
                           "(meta.description_hash differs); rebuild with `beltarm fmu build`")
    if trajectory is None:
        dt, seconds = REST_STEP_S, 1.0 if seconds is None else seconds
        theta0, theta_dot0 = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    else:
        dt, seconds = trajectory.dt, trajectory.duration_s if seconds is None else seconds
        theta0, theta_dot0 = trajectory.joint_angle[0], trajectory.joint_velocity[0]
    if not (np.isfinite(seconds) and seconds > 0):
        raise BeltarmError(f"--seconds {seconds}: expected a duration > 0 s")
    steps = max(1, int(round(seconds / dt)))
    names = {group: [f"{group}_{i + 1}" for i in range(N_JOINTS)] for group in OUTPUT_GROUPS}
    flat = [n for group in OUTPUT_GROUPS for n in names[group]] + ["total_energy"]
    record = np.empty((steps + 1, len(flat)))
    start = time.perf_counter()
    with PlantFMU(fmu_path, {**pose_parameters(theta0, theta_dot0), **(parameters or {})}) as plant:
        record[0] = plant.get(flat)
        for k in range(steps):
            if trajectory is not None:
                plant.set_motor_torques(trajectory.motor_torque[min(k, trajectory.n_intervals - 1)])
            plant.step(dt)
            record[k + 1] = plant.get(flat)
    wall = time.perf_counter() - start
    outputs = {group: record[:, g * N_JOINTS:(g + 1) * N_JOINTS] for g, group in enumerate(OUTPUT_GROUPS)}
    outputs["total_energy"] = record[:, -1]
    t = np.arange(steps + 1) * dt
    plan = None
    if trajectory is not None:
        plan = np.stack([np.interp(t, trajectory.time, trajectory.joint_angle[:, i]) for i in range(N_JOINTS)], axis=1)
    return Replay(t, outputs, plan, wall)


def plot_replay(result: Replay, path) -> None:
    """Joint angles (FMU and plan), their difference to the plan, and the belt torques over time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    error = result.joint_angle_error
    rows = 2 if error is None else 3
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.6 * rows), sharex=True)
    for i in range(N_JOINTS):
        line, = axes[0].plot(result.time, result.outputs["joint_angle"][:, i], label=f"theta_{i + 1} (FMU)")
        if error is not None:
            axes[0].plot(result.time, result.plan_joint_angle[:, i], "--", color=line.get_color(),
                         label=f"theta_{i + 1} (plan)")
            axes[1].plot(result.time, error[:, i], color=line.get_color(), label=f"theta_{i + 1} - plan")
        axes[-1].plot(result.time, result.outputs["belt_torque"][:, i], label=f"beta_{i + 1}")
    axes[0].set_ylabel("joint angle (rad)")
    if error is not None:
        axes[1].set_ylabel("FMU - plan (rad)")
    axes[-1].set_ylabel("belt torque (Nm)")
    axes[-1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    fig.suptitle(OPEN_LOOP_TITLE if error is not None else "the plant FMU at rest (no input)", fontsize=10)
    if error is not None:
        fig.text(0.5, 0.005, OPEN_LOOP_NOTE, ha="center", va="bottom", fontsize=7.5, wrap=True)
    fig.tight_layout(rect=(0, 0.035 if error is not None else 0, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)

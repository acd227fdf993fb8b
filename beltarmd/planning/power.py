"""Power analysis of a trajectory in joint and motor space (paper Fig. 6).

Joint power P_i = tau_i theta_dot_i, motor power P_j = zeta_j mu_dot_j (W), with zeta = S^-T tau and
mu_dot = S theta_dot: the totals agree (eq. 6), the single joints and motors do not. Per space:

- peak power (W): the largest |P(t)| of any single joint or motor;
- loss (J): the energy the joints or motors absorb, the sum over them of the integral of their negative
  power, reported as a positive number (-sum_j int min(P_j, 0) dt).

Torques are held over each interval (zero-order hold), so P_k = tau_k theta_dot_k is taken at the start
of interval k and integrated by the rectangle rule over dt.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.transmission import Transmission


@dataclass
class SpacePower:
    power_W: np.ndarray    # (N, 4) per joint or motor
    peak_W: float
    loss_J: float

    def as_dict(self) -> dict:
        return {"peak_W": self.peak_W, "loss_J": self.loss_J}

    @classmethod
    def of(cls, power: np.ndarray, dt: float) -> "SpacePower":
        """Peak and loss of powers (N, 4) W sampled every dt s (module docstring)."""
        return cls(power, float(np.abs(power).max()), float(-np.minimum(power, 0.0).sum() * dt))


@dataclass
class PowerAnalysis:
    time: np.ndarray       # (N,) s, start of each interval
    joint: SpacePower
    motor: SpacePower

    def as_dict(self) -> dict:
        return {"joint": self.joint.as_dict(), "motor": self.motor.as_dict()}


def power_analysis(transmission: Transmission, time: np.ndarray, joint_velocity: np.ndarray,
                   joint_torque: np.ndarray) -> PowerAnalysis:
    """Powers of a trajectory: time (N+1,) s, joint_velocity (N+1, 4) rad/s, joint_torque (N, 4) Nm."""
    time = np.asarray(time, float)
    n = len(joint_torque)
    velocity = np.asarray(joint_velocity, float)[:n]
    tau = np.asarray(joint_torque, float)
    dt = float(time[1] - time[0])
    joint = tau * velocity
    motor = transmission.motor_torques(tau) * transmission.motor_velocities(velocity)
    return PowerAnalysis(time[:n], SpacePower.of(joint, dt), SpacePower.of(motor, dt))


def plot_power(cases: dict[str, PowerAnalysis], path, title: str | None = None) -> None:
    """A PNG in the manner of Fig. 6: motor power over time per case (negative areas shaded), then bars of
    peak power and loss in joint and motor space for every case."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(cases)
    fig = plt.figure(figsize=(11, 3.0 * len(names) + 3.2))
    grid = fig.add_gridspec(len(names) + 1, 2, height_ratios=[1.0] * len(names) + [1.1])
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, name in enumerate(names):
        a = cases[name]
        for col, (space, label) in enumerate(((a.joint, "joint i: tau_i theta_dot_i"),
                                              (a.motor, "motor j: zeta_j mu_dot_j"))):
            ax = fig.add_subplot(grid[row, col])
            for j in range(space.power_W.shape[1]):
                p = space.power_W[:, j]
                ax.plot(a.time, p, color=colors[j], lw=1.2, label=f"{j + 1}")
                ax.fill_between(a.time, p, 0.0, where=p < 0, color=colors[j], alpha=0.3, lw=0)
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_title(f"{name}: {'joint' if col == 0 else 'motor'} power "
                         f"(peak {space.peak_W:.0f} W, loss {space.loss_J:.1f} J)", fontsize=9)
            ax.set_ylabel("P (W)")
            if row == len(names) - 1:
                ax.set_xlabel("t (s)")
            if row == 0:
                ax.legend(title=label, fontsize=7, title_fontsize=7, ncol=4, loc="upper right")
    x = np.arange(len(names))
    for col, (key, unit) in enumerate((("peak_W", "peak power (W)"), ("loss_J", "energy loss (J)"))):
        ax = fig.add_subplot(grid[-1, col])
        joint = [getattr(cases[n].joint, key) for n in names]
        motor = [getattr(cases[n].motor, key) for n in names]
        ax.bar(x - 0.2, joint, 0.4, label="joint space")
        ax.bar(x + 0.2, motor, 0.4, label="motor space")
        ax.set_xticks(x, names)
        ax.set_ylabel(unit)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

"""beltarm plot: a run on one page: joint angles planned vs measured vs true, motor torques with their
limits, motor power with the negative areas shaded, and the loop's jitter and compute-time histograms.

Input: a recording of the daemon or of ``beltarm cosim --record`` (``.mcap``, ``beltarmd.daemon.recorder``),
or a trajectory file (``.npz``: the plan alone, so no measured or true angles and no loop figures).
Motor power is P_j = zeta_j mu_dot_j with the motors' measured torques where there are some
(``beltarmd.planning.power``); its loss is the energy the motors absorb.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..control.operating_modes import Mode
from ..errors import BeltarmError
from ..model.transmission import Transmission
from ..planning.power import power_analysis

JOINT_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
PLOT_POINTS = 2000        # a line of more samples is drawn as each bucket's min and max (the page is ~700 px wide)
FOLLOWING = (Mode.HOLD, Mode.MOVING, Mode.TRACKING)     # modes in which the controller has a reference
RECORDING_FIELDS = ("stamp_ns", "time", "mode", "reference_joint_angle", "joint_angle", "motor_torque_cmd",
                    "motor_torque", "motor_velocity", "jitter_us", "compute_us")   # what the page draws


@dataclass
class RunData:
    """What the plot shows; every array is per sample (K of them), time in s from the first sample."""

    title: str
    time: np.ndarray                        # (K,) s
    structure_matrix: np.ndarray            # S (4, 4): mu = S theta
    torque_limits_Nm: np.ndarray            # (4,)
    joint_angle_ref: np.ndarray | None      # (K, 4) rad, planned (the reference the controller tracked),
                                            # at time + reference_lead_s
    joint_angle: np.ndarray | None          # (K, 4) rad, measured (the controller's estimate)
    truth_time: np.ndarray | None           # (M,) s, on the same time axis
    joint_angle_true: np.ndarray | None     # (M, 4) rad, the plant's truth (simulated arm only)
    motor_torque_cmd: np.ndarray            # (K, 4) Nm, commanded (planned for a trajectory file)
    motor_torque: np.ndarray | None         # (K, 4) Nm, measured (the motors' replies)
    motor_velocity: np.ndarray              # (K, 4) rad/s
    jitter_us: np.ndarray | None = None     # (K,) wake-up after the deadline
    compute_us: np.ndarray | None = None    # (K,) state in -> commands out
    mode: np.ndarray | None = None          # (K,) the daemon's Mode (TRACKING and FAULT are shaded)
    reference_lead_s: float = 0.0           # the controller samples its reference where its command acts

    @property
    def reference_time(self) -> np.ndarray:
        return self.time + self.reference_lead_s


def add_parser(p):
    p.add_argument("file", metavar="FILE.mcap|FILE.npz", help="a recorded run or a trajectory file")
    p.add_argument("--output", metavar="PNG", help="the image to write (default: FILE with .png)")
    p.add_argument("--config", help="arm description YAML for a trajectory file (default: config/beltarm.yaml)")


def run(args) -> int:
    path = Path(args.file)
    if not path.is_file():
        raise BeltarmError(f"{path}: no such file")
    if path.suffix == ".mcap":
        data = run_from_recording(path)
    elif path.suffix == ".npz":
        data = run_from_trajectory(path, args.config)
    else:
        raise BeltarmError(f"{path}: expected a recording (.mcap) or a trajectory file (.npz)")
    output = Path(args.output) if args.output else path.with_suffix(".png")
    plot_run(data, output)
    print(f"wrote {output}")
    return 0


# ---------------------------------------------------------------------- the sources
def run_from_trajectory(path: Path, config_path=None) -> RunData:
    """A trajectory file: its plan (angles, motor torques, motor velocities S theta_dot)."""
    from ..description.config import load_config
    from ..planning.library import load_trajectory
    from ..model.arm import load_arm

    config = load_config(config_path)
    traj = load_trajectory(path, config)
    arm = load_arm(config)
    S = arm.transmission.S
    n = traj.n_intervals
    return RunData(title=f"trajectory {path.name} (planned)", time=traj.time[:n], structure_matrix=S,
                   torque_limits_Nm=np.asarray(arm.torque_limits_Nm), joint_angle_ref=traj.joint_angle[:n],
                   joint_angle=None, truth_time=None, joint_angle_true=None, motor_torque_cmd=traj.motor_torque,
                   motor_torque=None, motor_velocity=traj.joint_velocity[:n] @ S.T)


def run_from_cosim(result, config, title: str = "beltarm cosim") -> RunData:
    """A :class:`~beltarmd.plant.cosim.CosimResult` (its per-tick log)."""
    from ..model.arm import load_arm

    log = result.log
    arm = load_arm(config)
    return RunData(title=title, time=log.time, structure_matrix=arm.transmission.S,
                   torque_limits_Nm=np.asarray(arm.torque_limits_Nm), joint_angle_ref=log.joint_angle_ref,
                   joint_angle=log.joint_angle, truth_time=log.time, joint_angle_true=log.joint_angle_true,
                   motor_torque_cmd=log.motor_torque_cmd, motor_torque=log.motor_torque,
                   motor_velocity=log.motor_velocity, compute_us=log.compute_us,
                   mode=log.mode, reference_lead_s=log.reference_lead_s)


def run_from_recording(path: Path) -> RunData:
    """A recording (``beltarmd.daemon.recorder``): its state, reference and truth channels."""
    from ..daemon.recorder import read_recording

    rec = read_recording(path, fields=RECORDING_FIELDS)
    state = rec.state
    if state is None or len(state["stamp_ns"]) < 2:
        raise BeltarmError(f"{path}: fewer than two state messages: nothing to plot")
    t0 = state["stamp_ns"][0]
    truth = rec.truth
    lock_step = rec.meta.get("source") == "cosim"         # no deadlines: its jitter fields are zero
    return RunData(title=f"recording {path.name} (arm {rec.meta.get('arm_id', '?')}, {rec.meta.get('source', '?')})",
                   time=(state["stamp_ns"] - t0) * 1e-9,
                   structure_matrix=np.asarray(rec.meta["structure_matrix"]),
                   torque_limits_Nm=np.asarray(rec.meta["torque_limits_Nm"]),
                   joint_angle_ref=state["reference_joint_angle"], joint_angle=state["joint_angle"],
                   truth_time=None if truth is None else (truth["stamp_ns"] - t0) * 1e-9,
                   joint_angle_true=None if truth is None else truth["joint_angle"],
                   motor_torque_cmd=state["motor_torque_cmd"], motor_torque=state["motor_torque"],
                   motor_velocity=state["motor_velocity"], jitter_us=None if lock_step else state["jitter_us"],
                   compute_us=state["compute_us"], mode=state["mode"],
                   reference_lead_s=float(rec.meta.get("reference_lead_s", 0.0)))


# ---------------------------------------------------------------------- the page
def envelope(t: np.ndarray, y: np.ndarray, points: int = PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) thinned to about ``points`` samples: each of ``points // 2`` buckets by its minimum and
    maximum in time order, so that peaks and spikes stay visible (no averaging). An all-NaN bucket stays
    NaN (a gap in the line)."""
    n = len(t)
    if n <= points:
        return t, y
    size = -(-n // (points // 2))                      # samples per bucket
    buckets = -(-n // size)
    padded = np.full(buckets * size, np.nan)
    padded[:n] = y
    block = padded.reshape(buckets, size)
    nan = np.isnan(block)
    lo = np.where(nan, np.inf, block).argmin(axis=1)
    hi = np.where(nan, -np.inf, block).argmax(axis=1)
    start = np.arange(buckets) * size
    idx = np.column_stack([start + np.minimum(lo, hi), start + np.maximum(lo, hi)]).ravel()
    idx = np.minimum(idx, n - 1)
    return t[idx], y[idx]


def _plot(ax, t, y, **kwargs):
    ax.plot(*envelope(np.asarray(t), np.asarray(y)), **kwargs)


def plot_run(data: RunData, path) -> Path:
    """Write the PNG; returns its path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(13, 11))
    (ax_angle, ax_error), (ax_torque, ax_power), (ax_jitter, ax_compute) = axes
    _angles(ax_angle, data)
    _errors(ax_error, data)
    _torques(ax_torque, data)
    _power(ax_power, data)
    _histogram(ax_jitter, data.jitter_us, "loop jitter: wake-up after the deadline",
               "no jitter: a co-simulation has no deadlines" if data.compute_us is not None
               else "no loop data in a planned trajectory")
    _histogram(ax_compute, data.compute_us, "compute time: state in -> commands out",
               "no loop data in a planned trajectory")
    for ax in (ax_angle, ax_error, ax_torque, ax_power):
        _shade_modes(ax, data)
        ax.set_xlim(data.time[0], data.time[-1])
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    fig.suptitle(data.title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def angles_title(d: RunData) -> str:
    """The angle panel's title: the curves it draws, and only those."""
    drawn = [what for what, data in (("planned (wide)", d.joint_angle_ref), ("measured (thin)", d.joint_angle),
                                     ("true (dotted)", d.joint_angle_true)) if data is not None]
    return "joint angles: " + (", ".join(drawn) or "none recorded")


def _angles(ax, d: RunData) -> None:
    for i, color in enumerate(JOINT_COLORS):
        if d.joint_angle_ref is not None:
            _plot(ax, d.reference_time, d.joint_angle_ref[:, i], color=color, lw=2.4, alpha=0.35,
                    label=f"θ{i + 1} planned")
        if d.joint_angle is not None:
            _plot(ax, d.time, d.joint_angle[:, i], color=color, lw=1.0, label=f"θ{i + 1} measured")
        if d.joint_angle_true is not None:
            _plot(ax, d.truth_time, d.joint_angle_true[:, i], color="k", lw=0.7, ls=":",
                    label="true" if i == 0 else None)
    ax.set_title(angles_title(d))
    ax.set_ylabel("θ (rad)")
    ax.legend(fontsize=7, ncol=3, loc="upper right")


@dataclass
class ReferenceError:
    time: np.ndarray            # (L,) s, where the reference is
    error_rad: np.ndarray       # (L, 4): actual - planned; nan where the controller follows no reference
    what: str                   # "true − planned" or "measured − planned"
    tracking: np.ndarray | None  # (L,) bool: TRACKING


def reference_error(d: RunData) -> ReferenceError | None:
    """Each joint's error against the reference, true - planned where the truth is known (else measured),
    at the times the reference is for, while the controller follows one (HOLD, MOVING, TRACKING).
    None when there is nothing to compare (a planned trajectory)."""
    if d.joint_angle_ref is None or (d.joint_angle is None and d.joint_angle_true is None):
        return None
    if d.joint_angle_true is not None:
        actual, actual_time, what = d.joint_angle_true, d.truth_time, "true − planned"
    else:
        actual, actual_time, what = d.joint_angle, d.time, "measured − planned"
    t = d.reference_time
    inside = t <= actual_time[-1]
    t = t[inside]
    interpolated = np.column_stack([np.interp(t, actual_time, actual[:, i]) for i in range(actual.shape[1])])
    error = interpolated - d.joint_angle_ref[inside]
    tracking = None
    if d.mode is not None:
        error[~np.isin(d.mode[inside], FOLLOWING)] = np.nan
        tracking = d.mode[inside] == Mode.TRACKING
    return ReferenceError(t, error, what, tracking)


def _errors(ax, d: RunData) -> None:
    e = reference_error(d)
    if e is None:
        ax.text(0.5, 0.5, "no measurement in a planned trajectory", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_title("tracking error")
        return
    for i, color in enumerate(JOINT_COLORS):
        _plot(ax, e.time, e.error_rad[:, i] * 1e3, color=color, lw=1.0, label=f"joint {i + 1}")
    what = e.what
    if e.tracking is not None and e.tracking.any():
        norm = np.linalg.norm(e.error_rad[e.tracking], axis=1)
        what += f"; in TRACKING rms {np.sqrt(np.mean(norm ** 2)) * 1e3:.2f}, max {norm.max() * 1e3:.2f} mrad"
    ax.set_title(f"tracking error: {what}", fontsize=9)
    ax.set_ylabel("mrad")
    ax.legend(fontsize=7, ncol=4, loc="upper right")


def _torques(ax, d: RunData) -> None:
    for j, color in enumerate(JOINT_COLORS):
        _plot(ax, d.time, d.motor_torque_cmd[:, j], color=color, lw=1.0, label=f"ζ{j + 1} commanded")
        if d.motor_torque is not None:
            _plot(ax, d.time, d.motor_torque[:, j], color=color, lw=0.6, ls="--", alpha=0.8)
    for j, limit in enumerate(np.unique(d.torque_limits_Nm)):
        ax.axhline(limit, color="k", lw=0.8, ls="-.", label="limit ±" + f"{limit:g} Nm" if j == 0 else None)
        ax.axhline(-limit, color="k", lw=0.8, ls="-.")
    peak = float(np.abs(d.motor_torque_cmd).max())
    ax.set_title(f"motor torques (commanded solid{', measured dashed' if d.motor_torque is not None else ''}); "
                 f"peak |ζ| {peak:.2f} Nm", fontsize=9)
    ax.set_ylabel("ζ (Nm)")
    ax.legend(fontsize=7, ncol=3, loc="upper right")


def _power(ax, d: RunData) -> None:
    zeta = d.motor_torque if d.motor_torque is not None else d.motor_torque_cmd
    transmission = Transmission(d.structure_matrix)
    a = power_analysis(transmission, d.time, transmission.joint_angles(d.motor_velocity),
                       transmission.joint_torques(zeta[:-1]))
    for j, color in enumerate(JOINT_COLORS):
        p = a.motor.power_W[:, j]
        tp, pp = envelope(a.time, p)
        ax.plot(tp, pp, color=color, lw=1.0, label=f"motor {j + 1}")
        ax.fill_between(tp, pp, 0.0, where=pp < 0, color=color, alpha=0.3, lw=0)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_title(f"motor power ζ_j μ̇_j, negative shaded (peak {a.motor.peak_W:.1f} W, "
                 f"loss {a.motor.loss_J:.2f} J)", fontsize=9)
    ax.set_ylabel("P (W)")
    ax.legend(fontsize=7, ncol=4, loc="upper right")


def _histogram(ax, values_us, title: str, empty: str) -> None:
    ax.set_title(title, fontsize=9)
    if values_us is None or len(values_us) == 0:
        ax.text(0.5, 0.5, empty, ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
        return
    v = np.asarray(values_us, float)
    p50, p99 = np.percentile(v, [50, 99])
    ax.hist(v, bins=np.linspace(min(0.0, v.min()), max(v.max(), 1.0), 80), color="tab:gray", log=True)
    for value, label, ls in ((p50, "p50", "--"), (p99, "p99", "-."), (v.max(), "max", ":")):
        ax.axvline(value, color="k", ls=ls, lw=0.9, label=f"{label} {value:.0f} us")
    ax.set_xlabel("us")
    ax.set_ylabel("ticks")
    ax.legend(fontsize=8)


def _shade_modes(ax, d: RunData) -> None:
    """TRACKING spans in purple, FAULT spans in red."""
    if d.mode is None:
        return
    for mode, color in ((Mode.TRACKING, "tab:purple"), (Mode.FAULT, "tab:red")):
        inside = np.concatenate([[False], d.mode == mode, [False]])
        edges = np.flatnonzero(np.diff(inside.astype(np.int8)))
        for start, end in zip(edges[::2], edges[1::2]):
            ax.axvspan(d.time[start], d.time[end - 1], color=color, alpha=0.07, lw=0)

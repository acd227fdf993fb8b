"""Trajectory files (.npz) and the trajectory library the daemon tracks.

A file holds one planned trajectory on a uniform time grid of N intervals:

========================  ===========  ==============================================================
key                       shape        meaning
========================  ===========  ==============================================================
``time``                  (N+1,)       s, uniform step, starts at 0
``joint_angle``           (N+1, 4)     theta (rad)
``joint_velocity``        (N+1, 4)     theta_dot (rad/s)
``joint_torque``          (N, 4)       tau (Nm), held over each interval (zero-order hold)
``motor_torque``          (N, 4)       zeta = S^-T tau (Nm)
``feedback_gain``         (N, 4, 8)    K of the last backward pass: u = u_ff + K (x_ref - x),
                                       x = [theta, theta_dot]; u is tau or zeta (``gain_space``)
``gain_space``            ()           "joint" (u = tau) or "actuation" (u = zeta)
``meta``                  ()           JSON: task (q0, qf, tf, dt), weights, space, cost, iterations,
                                       torque limits, converged, description_hash
========================  ===========  ==============================================================

Optional: the belt-aware tracking data (``beltarm belt-gains``, :mod:`.belt_lqr`; ``meta.belt`` says how
they were made). Index k < N is the command of interval k, computed in tick k-1 from the augmented state
z = [theta, theta_dot, mu, mu_dot, pending command, q] (29) there, q the observer's nine unknowns (a joint
torque disturbance, each belt's stiffness error, the payload's mass error; nominal 0); row N is the regulator
that holds the goal
afterwards (infinite-horizon gains at rest there). A file has all of them or none; files without them load
as before (``Trajectory.belt`` is None; ``--feedback belt_lqr`` then tracks with pd and says so).

========================  ===========  ==============================================================
``belt_state``            (N+1, 29)    nominal z at tick k-1 (rad, rad/s, rad, rad/s, Nm, Nm, -, kg)
``belt_command``          (N+1, 4)     nominal motor torque command of interval k (Nm)
``belt_gain``             (N+1,4,29)   u_k = belt_command[k] + belt_gain[k] (belt_state[k] - z)
``belt_transition``       (N+1,16,29)  observer: dx at tick k-1 = belt_transition[k] dz at tick k-2
``belt_observer_gain``    (N+1,25,8)   Kalman gain of [x, q] at tick k-1 on the [mu, mu_dot] innovation
========================  ===========  ==============================================================

Loading checks keys, shapes, finiteness, the time step and that ``meta.description_hash`` equals the
arm description's (``ArmConfig.description_hash``); any problem raises :class:`TrajectoryFileError`
naming the file and the field.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..description.config import ArmConfig
from ..errors import TrajectoryFileError
from ..joints import N_JOINTS

GAIN_SPACES = ("joint", "actuation")
ARRAY_KEYS = ("time", "joint_angle", "joint_velocity", "joint_torque", "motor_torque", "feedback_gain")
KEYS = ARRAY_KEYS + ("gain_space", "meta")
N_UNKNOWNS = 2 * N_JOINTS + 1     # the observer's: joint torque disturbance, belt stiffness errors, payload mass error
N_BELT_STATE = 5 * N_JOINTS + N_UNKNOWNS   # theta, theta_dot, mu, mu_dot, pending command, the unknowns
BELT_SHAPES = {"belt_state": (N_BELT_STATE,), "belt_command": (N_JOINTS,), "belt_gain": (N_JOINTS, N_BELT_STATE),
               "belt_transition": (4 * N_JOINTS, N_BELT_STATE),
               "belt_observer_gain": (4 * N_JOINTS + N_UNKNOWNS, 2 * N_JOINTS)}
BELT_KEYS = tuple(BELT_SHAPES)
TIME_STEP_RTOL = 1e-6  # allowed relative spread of the time steps


@dataclass
class Trajectory:
    time: np.ndarray             # (N+1,) s
    joint_angle: np.ndarray      # (N+1, 4) rad
    joint_velocity: np.ndarray   # (N+1, 4) rad/s
    joint_torque: np.ndarray     # (N, 4) Nm
    motor_torque: np.ndarray     # (N, 4) Nm
    feedback_gain: np.ndarray    # (N, 4, 8): u = u_ff + K (x_ref - x)
    gain_space: str              # "joint" | "actuation"
    meta: dict = field(default_factory=dict)
    belt: dict | None = None     # the optional belt_* arrays (BELT_KEYS), None when the file has none

    @property
    def n_intervals(self) -> int:
        return len(self.joint_torque)

    @property
    def dt(self) -> float:
        """Time step (s)."""
        return float(self.time[1] - self.time[0])

    @property
    def duration_s(self) -> float:
        return float(self.time[-1] - self.time[0])

    @property
    def state(self) -> np.ndarray:
        """x = [theta, theta_dot] (N+1, 8)."""
        return np.concatenate([self.joint_angle, self.joint_velocity], axis=1)

    @property
    def feedforward(self) -> np.ndarray:
        """u_ff (N, 4) in ``gain_space``: tau (Nm) for "joint", zeta (Nm) for "actuation"."""
        return self.joint_torque if self.gain_space == "joint" else self.motor_torque


def save_trajectory(path: str | Path, traj: Trajectory) -> Path:
    """Write ``traj`` to ``path`` (.npz, uncompressed). Returns the path."""
    path = Path(path)
    if path.suffix != ".npz":
        raise TrajectoryFileError(f"{path}: trajectory files end in .npz")
    _check(path, {k: getattr(traj, k) for k in ARRAY_KEYS}, traj.gain_space)
    belt = {} if traj.belt is None else {k: np.asarray(v, dtype=float) for k, v in traj.belt.items()}
    if belt:
        _check_belt(path, belt, traj.n_intervals)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, **{k: np.asarray(getattr(traj, k), dtype=float) for k in ARRAY_KEYS}, **belt,
                 gain_space=np.array(traj.gain_space), meta=np.array(json.dumps(traj.meta, sort_keys=True)))
    return path


def load_trajectory(path: str | Path, config: ArmConfig | None = None, belt: bool = True) -> Trajectory:
    """Read and check a trajectory file; with ``config``, also that it was planned for that arm.
    ``belt=False``: its belt-aware gains are left unread (``beltarm belt-gains`` replaces them)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in KEYS if k not in npz.files]
            if missing:
                raise TrajectoryFileError(f"{path}: missing field(s) {missing} (a trajectory file has {list(KEYS)})")
            arrays = {k: npz[k] for k in ARRAY_KEYS}
            belt_arrays = {k: npz[k] for k in BELT_KEYS if k in npz.files} if belt else {}
            gain_space = str(npz["gain_space"])
            meta_text = str(npz["meta"])
    except TrajectoryFileError:
        raise
    except FileNotFoundError:
        raise TrajectoryFileError(f"{path}: no such trajectory file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise TrajectoryFileError(f"{path}: not a readable .npz trajectory file ({exc})") from None
    for k, a in arrays.items():
        if a.dtype.kind not in "fi":
            raise TrajectoryFileError(f"{path}: field '{k}' must be numeric, got dtype {a.dtype}")
        arrays[k] = a.astype(float)
    try:
        meta = json.loads(meta_text)
    except json.JSONDecodeError as exc:
        raise TrajectoryFileError(f"{path}: field 'meta' is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise TrajectoryFileError(f"{path}: field 'meta' must be a JSON object")
    _check(path, arrays, gain_space)
    if belt_arrays:
        _check_belt(path, belt_arrays, len(arrays["time"]) - 1)
    if config is not None:
        digest = meta.get("description_hash")
        if digest != config.description_hash:
            raise TrajectoryFileError(
                f"{path}: field 'meta.description_hash' is {str(digest)[:12]}..., but the arm description "
                f"{config.path} hashes to {config.description_hash[:12]}...: planned for another arm "
                f"(or the description changed since); re-plan with `beltarm plan`")
    return Trajectory(**arrays, gain_space=gain_space, meta=meta, belt=belt_arrays or None)


def _check_belt(path: Path, belt: dict, n: int) -> None:
    missing = [k for k in BELT_KEYS if k not in belt]
    if missing:
        raise TrajectoryFileError(f"{path}: has belt-aware gains but lacks {missing} (all of {list(BELT_KEYS)} "
                                  f"or none)")
    for key, tail in BELT_SHAPES.items():
        a = np.asarray(belt[key])
        if a.dtype.kind not in "fi":
            raise TrajectoryFileError(f"{path}: field '{key}' must be numeric, got dtype {a.dtype}")
        if a.shape != (n + 1, *tail):
            raise TrajectoryFileError(f"{path}: field '{key}' must have shape {(n + 1, *tail)} (N = {n}), "
                                      f"got {a.shape}; rebuild the belt gains with `beltarm belt-gains`")
        bad = ~np.isfinite(a.astype(float))
        if bad.any():
            raise TrajectoryFileError(f"{path}: field '{key}' has {int(bad.sum())} non-finite value(s), "
                                      f"first at index {np.argwhere(bad)[0].tolist()}")
        belt[key] = a.astype(float)


def _check(path: Path, a: dict, gain_space: str) -> None:
    def fail(key, what):
        raise TrajectoryFileError(f"{path}: field '{key}' {what}")

    t = np.asarray(a["time"])
    if t.ndim != 1 or len(t) < 2:
        fail("time", f"must have shape (N+1,) with N >= 1, got {t.shape}")
    n = len(t) - 1
    expected = {"joint_angle": (n + 1, N_JOINTS), "joint_velocity": (n + 1, N_JOINTS),
                "joint_torque": (n, N_JOINTS), "motor_torque": (n, N_JOINTS),
                "feedback_gain": (n, N_JOINTS, 2 * N_JOINTS)}
    for key, shape in expected.items():
        if np.shape(a[key]) != shape:
            fail(key, f"must have shape {shape} (N = {n} from 'time'), got {np.shape(a[key])}")
    for key in ARRAY_KEYS:
        bad = ~np.isfinite(np.asarray(a[key], dtype=float))
        if bad.any():
            fail(key, f"has {int(bad.sum())} non-finite value(s), first at index {np.argwhere(bad)[0].tolist()}")
    steps = np.diff(t)
    dt = steps.mean()
    if not dt > 0:
        fail("time", "must increase")
    if np.abs(steps - dt).max() > TIME_STEP_RTOL * dt:
        k = int(np.abs(steps - dt).argmax())
        fail("time", f"must have a uniform step; step {k} is {steps[k]:.9g} s, the mean {dt:.9g} s")
    if abs(t[0]) > TIME_STEP_RTOL * dt:
        fail("time", f"must start at 0, starts at {t[0]:.9g} s")
    if gain_space not in GAIN_SPACES:
        fail("gain_space", f"must be one of {GAIN_SPACES}, got {gain_space!r}")


class TrajectoryLibrary:
    """A directory of trajectory files (default: the config's ``control.trajectory_dir``).

    What a request may name is confined (:meth:`path`): a library name, or a file inside the library or
    one of ``extra_dirs`` (the config's ``control.extra_trajectory_dirs``); any other path is refused
    before it is looked at, so a request cannot probe whether a file exists elsewhere."""

    def __init__(self, directory: str | Path | None = None, config: ArmConfig | None = None, extra_dirs=None):
        if directory is None and config is None:
            raise ValueError("TrajectoryLibrary needs a directory or a config")
        self.directory = Path(directory) if directory is not None else config.trajectory_dir
        self.config = config
        if extra_dirs is None:
            extra_dirs = config.extra_trajectory_dirs if config is not None else ()
        self.roots = [self.directory, *map(Path, extra_dirs)]

    def names(self) -> list[str]:
        """Names (file stems) of the trajectories in the directory, sorted."""
        if not self.directory.is_dir():
            return []
        return sorted(p.stem for p in self.directory.glob("*.npz"))

    def path(self, name_or_path: str | Path) -> Path:
        """A bare name ("paper_actuation") is looked up in the directory; a path (relative: to the
        directory) must lie, symlinks resolved, inside the directory or an extra one: else refused."""
        if "\x00" in str(name_or_path):                  # no file has one: realpath would raise
            raise TrajectoryFileError(f"{name_or_path!r}: a trajectory name or path has no NUL byte; not looked up")
        p = Path(name_or_path)
        if p.suffix != ".npz" and p.parent == Path("."):
            p = Path(f"{p.name}.npz")
        real = Path(os.path.realpath(p if p.is_absolute() else self.directory / p))
        for root in self.roots:
            top = Path(os.path.realpath(root))
            if real != top and real.is_relative_to(top):
                return real
        raise TrajectoryFileError(f"{name_or_path}: not a trajectory name nor a file inside the trajectory "
                                  f"directories {[str(r) for r in self.roots]} (control.trajectory_dir, "
                                  f"control.extra_trajectory_dirs); not looked up")

    def local_path(self, name_or_path: str | Path) -> Path:
        """For the local user's own tools (``beltarm cosim``, ``beltarm belt-gains``): a library name's file,
        or any file path as given. The daemon's ``run`` query uses :meth:`path` (confined)."""
        p = Path(name_or_path)
        return p if p.suffix == ".npz" or p.parent != Path(".") else self.path(name_or_path)

    def load_local(self, name_or_path: str | Path, belt: bool = True) -> Trajectory:
        """:meth:`local_path`'s trajectory (a library name, or any file path the user can read)."""
        p = self.local_path(name_or_path)
        if not p.exists():
            raise TrajectoryFileError(f"{p}: no such trajectory; the library {self.directory} has {self.names()}")
        return load_trajectory(p, self.config, belt)

    def load(self, name_or_path: str | Path, belt: bool = True) -> Trajectory:
        p = self.path(name_or_path)
        if not p.exists():
            raise TrajectoryFileError(f"{p}: no such trajectory; the library {self.directory} has {self.names()}")
        return load_trajectory(p, self.config, belt)

"""Modal analysis of the compliant arm (paper §VI-A, Fig. 5): (K_theta - omega^2 M(theta)) v = 0."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .arm import Arm


@dataclass
class ModalResult:
    poses: np.ndarray            # (N, 4) rad
    frequencies_hz: np.ndarray   # (N, 4), ascending per pose
    involvement: np.ndarray      # (N, 4 modes, 4 joints): |v_i| of the unit eigenvector
    seconds: float

    @property
    def min_hz(self) -> np.ndarray:
        return self.frequencies_hz.min(axis=0)

    @property
    def max_hz(self) -> np.ndarray:
        return self.frequencies_hz.max(axis=0)


def mass_matrices(model: pin.Model, poses: np.ndarray) -> np.ndarray:
    """M(theta) for each pose (N, nq) -> (N, nv, nv), symmetric (Pinocchio's CRBA)."""
    data = model.createData()
    out = np.empty((len(poses), model.nv, model.nv))
    for k, q in enumerate(poses):
        M = pin.crba(model, data, q)
        out[k] = np.triu(M) + np.triu(M, 1).T
    return out


def generalized_modes(K: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched (K - w^2 M) v = 0 for a constant K and M of shape (N, n, n).

    Returns (omega in rad/s (N, n) ascending, unit eigenvectors (N, n, n) with modes in columns).
    Uses M = L L^T: L^-1 K L^-T y = w^2 y, v = L^-T y.
    """
    L = np.linalg.cholesky(M)
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    Linv = np.linalg.solve(L, eye)
    A = Linv @ K @ np.swapaxes(Linv, -1, -2)
    w2, Y = np.linalg.eigh(A)
    V = np.swapaxes(Linv, -1, -2) @ Y
    V /= np.linalg.norm(V, axis=-2, keepdims=True)
    return np.sqrt(np.clip(w2, 0.0, None)), V


def modal_analysis(arm: Arm, samples: int = 5000, seed: int = 0, poses: np.ndarray | None = None) -> ModalResult:
    """Eigenfrequencies (Hz) and joint involvement over random poses theta_i in (-pi, pi)."""
    start = time.perf_counter()
    if poses is None:
        poses = np.random.default_rng(seed).uniform(-np.pi, np.pi, size=(samples, arm.model.nq))
    M = mass_matrices(arm.model, poses)
    omega, V = generalized_modes(arm.joint_stiffness, M)
    involvement = np.abs(np.swapaxes(V, -1, -2))  # (N, mode, joint)
    return ModalResult(poses, omega / (2 * np.pi), involvement, time.perf_counter() - start)


def decoupled_modes(result: ModalResult) -> dict[int, tuple[float, float, list[int]]]:
    """Joints with a mode of their own that no pose changes: {joint index: (frequency Hz, involvement,
    the mode numbers it takes in frequency order)}. A joint has one when, at every pose, exactly one mode
    moves it mostly (involvement > 0.5) and those samples share one frequency and involvement."""
    out = {}
    for joint in range(result.involvement.shape[2]):
        own = result.involvement[:, :, joint] > 0.5
        if not (own.sum(axis=1) == 1).all():
            continue
        f, inv = result.frequencies_hz[own], result.involvement[:, :, joint][own]
        if np.ptp(f) <= 1e-3 * float(f.mean()) and np.ptp(inv) <= 1e-3:
            out[joint] = (float(f.mean()), float(inv.mean()), sorted({int(m) + 1 for m in np.nonzero(own)[1]}))
    return out


INVOLVEMENT_CAPTION = ("Involvement of joint i in a mode: |v_i| of the mode's unit eigenvector v at a sampled pose "
                       "(1: the mode moves joint i alone, 0: not at all).")


def plot_modes(result: ModalResult, path) -> None:
    """Fig. 5 style: frequency (Hz) against involvement, one panel per joint, all modes overlaid. A mode
    whose frequency does not change with the pose (joint 4's decoupled mode on the paper's arm) collapses
    to one point; it is drawn large and labelled with its frequency so that it does not read as missing."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = result.frequencies_hz.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.0 * n + 0.6), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    decoupled = decoupled_modes(result)
    for joint, ax in enumerate(axes):
        for mode in range(n):
            ax.scatter(result.frequencies_hz[:, mode], result.involvement[:, mode, joint], s=2,
                       color=colors[mode % len(colors)], alpha=0.5, label=f"mode {mode + 1}")
        if joint in decoupled:
            fx, fy, numbers = decoupled[joint]
            ax.scatter([fx], [fy], s=110, facecolor="none", edgecolor="k", lw=1.4, zorder=3)
            ax.annotate(f"joint {joint + 1}'s own mode: {fx:.1f} Hz at every pose, involvement {fy:.2f}\n"
                        f"(decoupled in mass and stiffness; mode {' or '.join(map(str, numbers))} "
                        f"by frequency order)", (fx, fy), xytext=(-14, -34), textcoords="offset points",
                        ha="right", fontsize=8, arrowprops={"arrowstyle": "-", "lw": 0.6})
        ax.set_ylabel(f"joint {joint + 1}\ninvolvement")
        ax.set_ylim(0, 1.1)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", markerscale=4, fontsize=7, ncol=n)
    axes[-1].set_xlabel("eigenfrequency (Hz)")
    axes[0].set_title(f"Eigenmodes over {len(result.poses)} random poses")
    fig.text(0.5, 0.005, INVOLVEMENT_CAPTION, ha="center", va="bottom", fontsize=7.5, wrap=True)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)

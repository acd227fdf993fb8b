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


def plot_modes(result: ModalResult, path) -> None:
    """Fig. 5 style: frequency (Hz) against involvement, one panel per joint, all modes overlaid."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = result.frequencies_hz.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.0 * n), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for joint, ax in enumerate(axes):
        for mode in range(n):
            ax.scatter(result.frequencies_hz[:, mode], result.involvement[:, mode, joint], s=2,
                       color=colors[mode % len(colors)], alpha=0.5, label=f"mode {mode + 1}")
        ax.set_ylabel(f"joint {joint + 1}\ninvolvement")
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", markerscale=4, fontsize=7, ncol=n)
    axes[-1].set_xlabel("eigenfrequency (Hz)")
    axes[0].set_title(f"Eigenmodes over {len(result.poses)} random poses")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

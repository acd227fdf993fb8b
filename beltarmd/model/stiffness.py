"""Belt stiffness (paper §IV): eq. (14) per motor chain, K_mu = diag(k_j), K_theta = S^T K_mu S (eq. 8)."""
from __future__ import annotations

import numpy as np


def chain_longitudinal_stiffness(stages) -> float:
    """Equivalent longitudinal stiffness kbar (N/m) of serial belts (BeltStageConfig) seen at the first belt, eq. (14).

    Each stage has ``kappa_N`` (force per unit strain) and ``free_length_m``, so k_i = kappa/L (N/m);
    stages after the first carry ``r_in_m``/``r_out_m`` of the double wheel before them (the belt
    before it arrives on r_in, this one leaves from r_out): forces scale by r_in/r_out down the chain.
    """
    compliance, ratio = 0.0, 1.0
    for i, stage in enumerate(stages):
        if i > 0:
            ratio *= stage.r_in_m / stage.r_out_m
        compliance += ratio ** 2 * stage.free_length_m / stage.kappa_N
    return 1.0 / compliance


def actuation_stiffness(belt_chains) -> np.ndarray:
    """Diagonal of K_mu (Nm/rad): k_j = r0_j^2 kbar_j for each motor's belt chain."""
    return np.array([c.motor_radius_m ** 2 * chain_longitudinal_stiffness(c.stages) for c in belt_chains])


def joint_stiffness(structure_matrix: np.ndarray, K_mu) -> np.ndarray:
    """K_theta = S^T K_mu S (Nm/rad) for a diagonal K_mu given as its diagonal or as a matrix."""
    K_mu = np.asarray(K_mu, dtype=float)
    K_mu = np.diag(K_mu) if K_mu.ndim == 1 else K_mu
    S = np.asarray(structure_matrix)
    return S.T @ K_mu @ S

"""Belt stiffness (eq. 14, eq. 8) and the modal analysis (Fig. 5)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from beltarmd.model.vibration_modes import decoupled_modes, generalized_modes, mass_matrices, modal_analysis, plot_modes
from beltarmd.model.stiffness import actuation_stiffness, chain_longitudinal_stiffness, joint_stiffness

K_THETA_BUILD = np.array([[17623, 1402, 213, 0], [1402, 5566, 213, 0], [213, 213, 213, 0], [0, 0, 0, 213]])


def test_single_belt_is_kappa_over_length():
    assert chain_longitudinal_stiffness([SimpleNamespace(kappa_N=2000.0, free_length_m=0.5)]) == pytest.approx(4000.0)


def test_two_stage_chain_by_hand():
    # belt 2 carries twice the force of belt 1 (r_in/r_out = 2), so its compliance counts four times
    stages = [SimpleNamespace(kappa_N=1000.0, free_length_m=1.0),
              SimpleNamespace(kappa_N=1000.0, free_length_m=1.0, r_in_m=0.02, r_out_m=0.01)]
    assert chain_longitudinal_stiffness(stages) == pytest.approx(1000.0 / 5.0)
    chain = SimpleNamespace(motor_radius_m=0.01, stages=stages)
    assert actuation_stiffness([chain])[0] == pytest.approx(0.01 ** 2 * 200.0)


def test_default_config_reproduces_papers_K_mu_and_K_theta(arm):
    np.testing.assert_allclose(arm.K_mu, [476.3, 264.35, 106.5, 106.5], atol=0.01)
    assert np.abs(arm.joint_stiffness - K_THETA_BUILD).max() <= 1.5
    np.testing.assert_allclose(joint_stiffness(arm.structure_matrix, np.diag(arm.K_mu)), arm.joint_stiffness)


def test_two_mass_chain_analytic():
    # masses m, m on springs k, k in series (fixed-free): w^2 = (k/m) (3 -+ sqrt 5) / 2
    k, m = 400.0, 2.0
    K = np.array([[2 * k, -k], [-k, k]])
    M = np.array([[[m, 0.0], [0.0, m]]])
    omega, V = generalized_modes(K, M)
    np.testing.assert_allclose(omega[0] ** 2, [k / m * (3 - np.sqrt(5)) / 2, k / m * (3 + np.sqrt(5)) / 2], rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(V[0], axis=0), 1.0)
    # first mode: both masses in phase, the outer one moving (1 + sqrt 5)/2 times more
    ratio = V[0, 1, 0] / V[0, 0, 0]
    assert ratio == pytest.approx((1 + np.sqrt(5)) / 2)


def test_batched_modes_match_scipy_at_random_poses(arm):
    poses = np.random.default_rng(3).uniform(-np.pi, np.pi, (5, 4))
    result = modal_analysis(arm, poses=poses)
    for k, q in enumerate(poses):
        M = pin.crba(arm.model, arm.model.createData(), q)
        M = np.triu(M) + np.triu(M, 1).T
        w2 = scipy.linalg.eigh(arm.joint_stiffness, M, eigvals_only=True)
        np.testing.assert_allclose(result.frequencies_hz[k], np.sqrt(w2) / (2 * np.pi), rtol=1e-9)


def test_joint_4_is_decoupled_and_near_73_hz(arm):
    result = modal_analysis(arm, samples=200, seed=5)
    # one mode per pose is purely joint 4, always at the same frequency
    pure = result.involvement[:, :, 3] > 0.999999
    assert pure.sum(axis=1).tolist() == [1] * 200
    f4 = result.frequencies_hz[pure]
    assert np.ptp(f4) < 1e-6 and f4[0] == pytest.approx(73.4, abs=0.1)


def test_the_fig5_plot_names_joint_4s_own_mode(arm, tmp_path):
    """The decoupled mode is one point in joint 4's panel: found, and labelled on the plot (issue 16)."""
    result = modal_analysis(arm, samples=200, seed=5)
    found = decoupled_modes(result)
    assert list(found) == [3]
    frequency, involvement, numbers = found[3]
    assert frequency == pytest.approx(73.4, abs=0.1) and involvement == pytest.approx(1.0)
    assert set(numbers) <= {3, 4}
    path = tmp_path / "fig5.png"
    plot_modes(result, path)
    assert path.stat().st_size > 10_000


def test_payload_lowers_the_lowest_mode(config):
    from beltarmd.model.arm import load_arm
    light = modal_analysis(load_arm(config, payload_kg=0.0), samples=300, seed=2).min_hz[0]
    heavy = modal_analysis(load_arm(config, payload_kg=1.0), samples=300, seed=2).min_hz[0]
    assert heavy < light


def test_mass_matrices_symmetric(arm):
    M = mass_matrices(arm.model, np.zeros((1, 4)))
    np.testing.assert_array_equal(M[0], M[0].T)

"""The OSQP torque filter: unconstrained it is zeta = S^-T tau, with limits it is the bounded least-squares optimum."""
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from beltarmd.control.filter import TorqueFilter
from beltarmd.model.arm import load_arm


@pytest.fixture(scope="module")
def transmission():
    return load_arm().transmission


def reference_solution(S, tau, zeta_max, w, eps, lower=None):
    """Bounded least squares by scipy (an independent solver): min ||[W S^T; sqrt(eps) I] z - [W tau; 0]||."""
    A = np.vstack([np.diag(w) @ S.T, np.sqrt(eps) * np.eye(4)])
    b = np.concatenate([w * tau, np.zeros(4)])
    return lsq_linear(A, b, bounds=(-zeta_max if lower is None else lower, zeta_max), tol=1e-12).x


def test_unconstrained_equals_inverse_transpose_map(transmission):
    f = TorqueFilter(transmission.S, 6.0, regularization=0.0)
    rng = np.random.default_rng(1)
    out = np.zeros(4)
    for _ in range(20):
        zeta_true = rng.uniform(-5.0, 5.0, 4)            # inside the limits
        tau = transmission.joint_torques(zeta_true)
        active = f.apply(tau, out)
        assert not active
        np.testing.assert_allclose(out, transmission.motor_torques(tau), atol=1e-5)
    assert f.active_ticks == 0 and f.ticks == 20


def test_small_regularization_barely_changes_the_unconstrained_answer(transmission):
    f = TorqueFilter(transmission.S, 6.0, regularization=1e-6)
    tau = transmission.joint_torques(np.array([2.0, -1.0, 0.5, 3.0]))
    out = np.zeros(4)
    f.apply(tau, out)
    np.testing.assert_allclose(out, [2.0, -1.0, 0.5, 3.0], atol=1e-4)


def test_limits_hold_exactly_and_match_bounded_least_squares(transmission):
    S = transmission.S
    w = np.array([1.0, 2.0, 0.5, 1.0])
    f = TorqueFilter(S, 6.0, joint_weight=w, regularization=1e-4)
    rng = np.random.default_rng(2)
    out = np.zeros(4)
    n_active = 0
    for _ in range(30):
        tau = transmission.joint_torques(rng.uniform(-15.0, 15.0, 4))   # mostly beyond the limits
        active = f.apply(tau, out)
        assert np.all(np.abs(out) <= 6.0), out                          # exact, not to OSQP's tolerance
        expected = reference_solution(S, tau, np.full(4, 6.0), w, 1e-4)
        np.testing.assert_allclose(out, expected, atol=2e-3)
        assert active == bool(np.any(np.abs(expected) > 6.0 - 1e-6))
        n_active += active
    assert n_active > 0 and f.active_ticks == n_active


def test_saturated_motor_sits_on_its_bound(transmission):
    f = TorqueFilter(transmission.S, [6.0, 6.0, 6.0, 6.0])
    tau = transmission.joint_torques(np.array([20.0, 0.0, 0.0, 0.0]))
    out = np.zeros(4)
    assert f.apply(tau, out)
    assert out[0] == 6.0


def test_rate_limit_bounds_the_change_per_tick(transmission):
    f = TorqueFilter(transmission.S, 6.0, rate_limit_Nm_s=1000.0, dt_s=1e-3)   # 1 Nm per tick
    tau = transmission.joint_torques(np.array([5.0, -5.0, 3.0, 0.0]))
    out = np.zeros(4)
    history = []
    for _ in range(8):
        f.apply(tau, out)
        history.append(out.copy())
    steps = np.abs(np.diff(np.vstack([np.zeros(4)] + history), axis=0))
    assert steps.max() <= 1.0 + 1e-12
    # the first tick is the weighted least-squares optimum within +-1 Nm of zero
    expected = reference_solution(transmission.S, tau, np.ones(4), np.ones(4), 1e-6)
    np.testing.assert_allclose(history[0], expected, atol=2e-3)
    assert np.isclose(np.abs(history[0]).max(), 1.0)
    np.testing.assert_allclose(history[-1], [5.0, -5.0, 3.0, 0.0], atol=1e-4)


def test_public_api_path_gives_the_same_answer(transmission):
    """The filter calls OSQP's extension object directly when it can; the wrapper's path agrees."""
    fast, plain = TorqueFilter(transmission.S, 6.0), TorqueFilter(transmission.S, 6.0)
    plain._core = None
    tau = transmission.joint_torques(np.array([9.0, -2.0, 1.0, 0.5]))
    a, b = np.zeros(4), np.zeros(4)
    assert fast.apply(tau, a) == plain.apply(tau, b)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_closed_form_matches_osqp_when_no_bound_is_active_and_osqp_takes_over_when_one_is(transmission):
    S = transmission.S
    w = np.array([1.0, 2.0, 0.5, 1.5])
    closed = TorqueFilter(S, 6.0, joint_weight=w, regularization=1e-4, rate_limit_Nm_s=2000.0)
    solver = TorqueFilter(S, 6.0, joint_weight=w, regularization=1e-4, rate_limit_Nm_s=2000.0)
    rng = np.random.default_rng(7)
    a, b = np.zeros(4), np.zeros(4)
    zeta = np.zeros(4)
    inside = osqp_used = 0
    for _ in range(200):
        zeta = np.clip(zeta + rng.normal(0.0, 1.0, 4), -8.0, 8.0)   # sometimes beyond a limit or the rate
        tau = transmission.joint_torques(zeta)
        active = closed.apply(tau, a)
        solver.ticks += 1
        solver._lower[:] = np.maximum(solver._previous - solver.rate_step, -6.0)
        solver._upper[:] = np.minimum(solver._previous + solver.rate_step, 6.0)
        active_osqp = solver._solve(tau, b)            # OSQP on the same problem, always
        np.testing.assert_allclose(a, b, atol=1e-4)
        assert active == active_osqp
        if closed.last_iterations == 0:
            inside += 1
            assert not active
        else:
            osqp_used += 1
        solver._previous[:] = a                        # both continue from the same answer
        closed._previous[:] = a
    assert inside > 20 and osqp_used > 20              # both paths were exercised
    assert 0 < closed.active_ticks <= osqp_used       # OSQP near a bound may find it inactive after all

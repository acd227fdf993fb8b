"""Goal profiles (beltarmd.planning.profiles): limits held, goals reached, fallback on the budget, the
time profile shorter than the smooth move, the paper's task as an energy goal."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.errors import GoalError
from beltarmd.planning.cost import QuadraticCost
from beltarmd.planning.library import load_trajectory
from beltarmd.planning.problem import PAPER_TASK
from beltarmd.planning.profiles import GoalPlanner, goal_planner, resimulate

REPO_TRAJECTORIES = __import__("pathlib").Path(__file__).resolve().parents[1] / "config" / "trajectories"
Q0 = np.array([0.2, 0.5, -0.3, 0.1])
QF = np.array([-0.6, 1.2, 0.4, -0.5])


@pytest.fixture(scope="module")
def planner(config):
    return goal_planner(config, {"time_budget_s": 5.0})   # generous: these tests judge plans, not speed


@pytest.fixture(scope="module")
def plans(planner):
    return {p: planner.plan(Q0, QF, p) for p in ("smooth", "energy", "time")}


def _check_contract(planner: GoalPlanner, plan, torque_limit):
    traj = plan.trajectory
    assert traj is not None and plan.fallback is None
    assert abs(traj.dt - planner.tick_s) < 1e-12                        # the loop's period
    assert np.abs(traj.motor_torque).max() <= torque_limit + 1e-9          # |zeta_j| <= limit, every tick
    np.testing.assert_allclose(traj.joint_torque, traj.motor_torque @ planner.S)   # tau = S^T zeta
    motor_velocity = traj.joint_velocity @ planner.S_T
    assert (np.abs(motor_velocity) < planner.velocity_range).all()        # the protocol's velocity range
    assert (traj.joint_angle >= planner.lower).all() and (traj.joint_angle <= planner.upper).all()
    np.testing.assert_allclose(traj.joint_angle[-1], QF, atol=1e-12)      # ends at the goal, at rest
    assert np.abs(traj.joint_velocity[-1]).max() == 0.0
    # the law the loop runs (u_ff + K (x_ref - x), 1 ms) on the planning model lands within the tolerance
    xs, _ = resimulate(planner.dyn, traj, planner.limit)
    assert np.abs(xs[-1, :4] - QF).max() < 0.01
    assert plan.motor_loss_J >= 0 and plan.peak_motor_power_W > 0


def test_energy_plan_holds_the_limits_and_reaches_the_goal(planner, plans):
    plan = plans["energy"]
    assert plan.used == "energy"
    _check_contract(planner, plan, 6.0)
    assert plan.duration_s == pytest.approx(planner.round_up(planner.smooth_duration(Q0, QF)))


def test_time_plan_is_shorter_than_the_smooth_move_within_the_margin(planner, plans):
    plan = plans["time"]
    assert plan.used == "time"
    _check_contract(planner, plan, 6.0 * (1 - planner.planning.time_margin))
    assert plan.duration_s < 0.8 * plans["smooth"].duration_s
    assert plan.duration_s <= plan.extra["quintic_duration_s"]
    # every duration the search kept was feasible, and nothing shorter that it tried was
    tried = plan.extra["durations_tried_s"]
    assert all(t >= plan.duration_s - 1e-9 for t, ok in tried if ok)


def test_smooth_plan_is_the_ruckig_move(plans, planner):
    plan = plans["smooth"]
    assert plan.used == "smooth" and plan.trajectory is None
    assert plan.duration_s == pytest.approx(planner.smooth_duration(Q0, QF))


@pytest.mark.parametrize("fallback, used", [("smooth", "smooth"), ("refuse", "refused")])
def test_budget_fallback(config, fallback, used):
    planner = goal_planner(config, {"time_budget_s": 1e-6, "budget_fallback": fallback})
    plan = planner.plan(Q0, QF, "energy")
    assert plan.used == used and plan.trajectory is None
    assert "planning.time_budget_s" in plan.fallback
    assert plan.summary()["fallback"] == plan.fallback


def test_bad_profile_and_duration_refused(planner):
    with pytest.raises(GoalError, match="profile"):
        planner.plan(Q0, QF, "fastest")
    with pytest.raises(GoalError, match="duration"):
        planner.plan(Q0, QF, "energy", -1.0)
    with pytest.raises(GoalError, match="duration"):
        planner.plan(Q0, QF, "time", 1.0)


@pytest.fixture(scope="module")
def paper_planner(config):
    """The energy profile on the paper's cost alone (planning.energy_loss_weight 0: no braking loss in the cost)."""
    return goal_planner(config, {"time_budget_s": 5.0, "energy_loss_weight": 0.0})


def test_paper_task_as_an_energy_goal_costs_within_2_percent_of_the_offline_solution(paper_planner):
    planner = paper_planner
    offline = load_trajectory(REPO_TRAJECTORIES / "paper_actuation.npz")
    plan = planner.plan(PAPER_TASK.q0, PAPER_TASK.qf, "energy", 0.8)
    assert plan.used == "energy" and plan.duration_s == pytest.approx(0.8) and not plan.extra["loss_in_cost"]
    # judged at the offline solution's own step: the 1 ms law rolled out, the paper's weights
    xs, us = resimulate(planner.dyn, plan.trajectory, planner.limit)
    cost = QuadraticCost.paper("actuation", PAPER_TASK.x_goal, PAPER_TASK.dt).total(xs, us)
    assert cost <= 1.02 * offline.meta["cost"]


def test_the_braking_loss_in_the_cost_lowers_the_motors_loss_against_the_papers_plan(planner, paper_planner, plans):
    # the default (planning.energy_loss_weight > 0) solves with the braking loss in the cost, within the limits
    # and reaching the goal (the contract test), losing less than the paper's cost alone
    with_loss, paper = plans["energy"], paper_planner.plan(Q0, QF, "energy")
    assert with_loss.extra["loss_in_cost"] and not paper.extra["loss_in_cost"] and paper.used == "energy"
    assert with_loss.duration_s == paper.duration_s
    assert with_loss.motor_loss_J < 0.8 * paper.motor_loss_J, (with_loss.motor_loss_J, paper.motor_loss_J)


def test_the_loss_term_gradients_are_its_derivatives(planner):
    from beltarmd.planning.cost import MotorLossCost
    rng = np.random.default_rng(3)
    n = 4
    xs, us = rng.normal(size=(n + 1, 8)) * 3.0, rng.normal(size=(n, 4))
    cost = MotorLossCost(np.zeros(8), [0.1] * 8, [10.0] * 4, [1.0] * 8, 0.01, S=planner.S, loss_weight=10.0)
    lx, lu = cost.running_gradients(xs, us)
    eps = 1e-6
    for k, i in [(0, 4), (1, 7), (2, 0), (3, 5)]:
        d = np.zeros_like(xs)
        d[k, i] = eps
        assert (cost.total(xs + d, us) - cost.total(xs - d, us)) / (2 * eps) == pytest.approx(lx[k, i], rel=1e-5)
    for k, i in [(0, 0), (3, 2)]:
        d = np.zeros_like(us)
        d[k, i] = eps
        assert (cost.total(xs, us + d) - cost.total(xs, us - d)) / (2 * eps) == pytest.approx(lu[k, i], rel=1e-5)
    H = cost.running_hessians(xs, us)                       # Gauss-Newton: symmetric, positive semidefinite
    assert H.shape == (n, 12, 12) and np.allclose(H, H.transpose(0, 2, 1))
    assert np.linalg.eigvalsh(H).min() > -1e-9


def test_plans_keep_the_joint_ranges_where_the_free_optimum_leaves_them(planner):
    # the energy optimum of this goal swings joint 3 0.7 rad past its range without the range penalty
    a, b = np.array([-1.43, 0.72, 1.81, -1.03]), np.array([-0.2, 1.88, 0.2, -0.4])
    for profile in ("energy", "time"):
        plan = planner.plan(a, b, profile)
        assert plan.used == profile, plan.fallback
        q = plan.trajectory.joint_angle
        assert (q >= planner.lower).all() and (q <= planner.upper).all()


def test_plans_keep_the_joint_ranges_between_the_knots(planner):
    # this goal's fastest plan had every knot inside joint 3's range and its 1 ms path 33 mrad outside
    # (between two knots), which the loop refused
    a, b = np.array([-1.878, 1.889, -1.14, 1.551]), np.array([0.905, -1.672, -1.714, 2.199])
    plan = planner.plan(a, b, "time")
    assert plan.used == "time", plan.fallback
    q = plan.trajectory.joint_angle
    assert (q >= planner.lower).all() and (q <= planner.upper).all()


def test_an_earlier_nearby_goal_warm_starts_the_solve(config):
    paper_cost = {"time_budget_s": 5.0, "energy_loss_weight": 0.0}    # the first solve, the one warm-started
    planner = goal_planner(config, paper_cost)
    first = planner.plan(Q0, QF, "energy", 0.8)
    assert first.extra["warm_start"] == "coarse"                   # nothing remembered: coarse knots first
    again = planner.plan(Q0, QF + 0.1, "energy", 0.8)              # 0.1 rad away: within WARM_RADIUS_RAD
    cold = goal_planner(config, paper_cost).plan(Q0, QF + 0.1, "energy", 0.8)
    assert again.extra["warm_start"] == "previous" and cold.extra["warm_start"] == "coarse"
    assert again.iterations < cold.iterations
    assert again.extra["cost"] == pytest.approx(cold.extra["cost"], rel=5e-3)
    far = planner.plan(Q0, -QF, "energy", 0.8)
    assert far.extra["warm_start"] == "coarse"


def test_a_cold_start_is_solved_on_coarse_knots_first_to_the_same_plan(config, monkeypatch):
    """No goal remembered: the quintic start is solved on knots twice as long first, then on the plan's own;
    the plan is the one the quintic start alone finds (cost within 1 %), reached within the limits."""
    from beltarmd.planning import profiles
    paper_cost = {"time_budget_s": 5.0, "energy_loss_weight": 0.0}
    coarse = goal_planner(config, paper_cost).plan(Q0, QF, "energy", 0.8)
    monkeypatch.setattr(profiles, "COARSE_TO_FINE", False)
    direct = goal_planner(config, paper_cost).plan(Q0, QF, "energy", 0.8)
    assert coarse.extra["warm_start"] == "coarse" and direct.extra["warm_start"] == "quintic"
    assert coarse.used == direct.used == "energy", (coarse.fallback, direct.fallback)
    assert coarse.extra["cost"] == pytest.approx(direct.extra["cost"], rel=1e-2)


def test_a_cycle_goal_again_starts_from_its_remembered_plan(config):
    planner = goal_planner(config, {"time_budget_s": 5.0})
    first = planner.plan(Q0, QF, "energy", 0.8)                    # (as many knots: the same duration)
    again = planner.plan(Q0, QF + 0.05, "energy", 0.8)             # the same pick, 0.05 rad off
    assert first.extra["loss_in_cost"] and again.extra["loss_in_cost"]
    assert again.extra["warm_start"] == "previous" and first.extra["warm_start"] == "coarse"
    assert again.iterations < first.iterations
    _check_contract_at(planner, again, QF + 0.05)


def _check_contract_at(planner, plan, goal):
    traj = plan.trajectory
    assert np.abs(traj.motor_torque).max() <= 6.0 + 1e-9
    np.testing.assert_allclose(traj.joint_angle[-1], goal, atol=1e-12)


# two goals of tools/bench_goals.py --seed 2412 (pairs 30 and 158)
FAR_A, FAR_B = np.array([1.5009, -1.6817, 0.8027, -1.3339]), np.array([-0.5959, 2.0897, 1.7548, 1.8575])
FAST_A, FAST_B = np.array([1.2519, 0.9879, -1.8458, -0.8063]), np.array([-1.7321, -0.0012, 1.7946, -0.5556])


def test_a_time_goal_the_solve_cannot_reach_at_the_quintics_duration_gets_a_longer_plan(planner):
    plan = planner.plan(FAR_A, FAR_B, "time")
    assert plan.used == "time" and plan.fallback is None, plan.fallback
    tried = plan.extra["durations_tried_s"]
    assert tried[0] == [plan.extra["quintic_duration_s"], False]          # infeasible there ...
    assert plan.duration_s > plan.extra["quintic_duration_s"]             # ... feasible longer
    assert all(t >= plan.duration_s - 1e-9 for t, ok in tried if ok)
    traj = plan.trajectory
    np.testing.assert_allclose(traj.joint_angle[-1], FAR_B, atol=1e-12)
    assert np.abs(traj.motor_torque).max() <= 6.0 * (1 - planner.planning.time_margin) + 1e-9


def test_a_fast_time_plan_keeps_its_motors_inside_their_velocity_range_and_is_tracked(config, planner):
    """Planned to the full protocol range (motor 2 at 197 of 200 rad/s), the loop's overshoot left the
    range, the replies saturated and the run was aborted 0.34 rad off its path: plans keep VELOCITY_MARGIN."""
    from beltarmd.planning.velocity_limits import VELOCITY_MARGIN, motor_velocity_ranges
    from beltarmd.plant.cosim import cosimulate
    plan = planner.plan(FAST_A, FAST_B, "time")
    assert plan.used == "time", plan.fallback
    mu_dot = np.abs(plan.trajectory.joint_velocity @ planner.S_T).max(axis=0)
    assert (mu_dot < VELOCITY_MARGIN * motor_velocity_ranges(planner.arm)).all(), mu_dot
    result = cosimulate(config, plan.trajectory, name="fast time goal")
    assert result.goal_state == "done", result.goal_reason
    assert result.report["rms_error_rad"] < 0.02

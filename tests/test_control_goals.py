"""Goal validation and ruckig moves, with the position-extrema check ruckig's community edition lacks."""
import numpy as np
import pytest

from beltarmd.control.goals import JerkLimitedMoves, validate_joint_goal
from beltarmd.description.config import load_config
from beltarmd.errors import GoalError


@pytest.fixture(scope="module")
def control():
    return load_config().control


@pytest.fixture(scope="module")
def planner(control):
    return JerkLimitedMoves(control)


def limits(control):
    return np.array(control.joint_lower_rad), np.array(control.joint_upper_rad)


@pytest.mark.parametrize("goal, words", [
    ([0.1, 0.2, 0.3], "4 joint angles"),
    ([0.1, 0.2, 0.3, 0.4, 0.5], "4 joint angles"),
    ([0.1, float("nan"), 0.0, 0.0], "joint 2 is nan"),
    ([0.1, 0.0, float("inf"), 0.0], "joint 3 is inf"),
    ([0.0, 0.0, 0.0, 9.0], "joint 4 = 9.0000 rad is outside"),
    (["a", 0, 0, 0], "must be 4 joint angles"),
    (None, "must be 4 joint angles"),
])
def test_bad_goals_are_refused_with_a_reason(control, goal, words):
    with pytest.raises(GoalError, match=words):
        validate_joint_goal(goal, *limits(control))


def test_good_goal_passes(control):
    q = validate_joint_goal([0.5, -0.5, 1.0, 0.0], *limits(control))
    assert q.dtype == float and q.shape == (4,)


def test_move_respects_the_kinematic_limits_and_ends_at_the_goal(planner, control):
    goal = np.array([1.0, -0.5, 0.8, -1.0])
    move = planner.plan(np.zeros(4), np.zeros(4), np.zeros(4), goal)
    p, v, a = np.zeros(4), np.zeros(4), np.zeros(4)
    dt = 1e-3
    t = np.arange(0.0, move.duration_s + dt, dt)
    ps, vs, accs = [], [], []
    for ti in t:
        move.sample(ti, p, v, a)
        ps.append(p.copy()), vs.append(v.copy()), accs.append(a.copy())
    ps, vs, accs = map(np.array, (ps, vs, accs))
    assert move.sample(move.duration_s, p, v, a)
    np.testing.assert_allclose(ps[-1], goal, atol=1e-9)
    assert np.all(np.abs(vs) <= np.array(control.max_velocity_rad_s) + 1e-9)
    assert np.all(np.abs(accs) <= np.array(control.max_acceleration_rad_s2) + 1e-9)
    jerk = np.abs(np.diff(accs, axis=0)) / dt
    assert np.all(jerk <= np.array(control.max_jerk_rad_s3) * 1.01)


def test_move_that_overshoots_a_limit_on_the_way_is_refused(planner, control):
    lower, upper = limits(control)
    # Moving fast towards joint 1's upper limit, retargeted to a goal just inside it: the stop overshoots.
    position = np.array([upper[0] - 0.5, 0.0, 0.0, 0.0])
    velocity = np.array([control.max_velocity_rad_s[0], 0.0, 0.0, 0.0])
    goal = np.array([upper[0] - 0.05, 0.0, 0.0, 0.0])
    validate_joint_goal(goal, lower, upper)     # the goal itself is fine
    with pytest.raises(GoalError, match="joint 1 to .* on the way, outside its limits"):
        planner.plan(position, velocity, np.zeros(4), goal)
    # From rest the same goal is reachable.
    planner.plan(position, np.zeros(4), np.zeros(4), goal)


def test_stop_comes_to_rest(planner):
    move = planner.plan_stop(np.zeros(4), np.array([2.0, -1.0, 0.0, 3.0]), np.zeros(4))
    p, v, a = np.zeros(4), np.zeros(4), np.zeros(4)
    assert move.sample(move.duration_s, p, v, a)
    np.testing.assert_allclose(v, 0.0, atol=1e-9)
    assert move.duration_s < 1.0


def test_an_arm_outside_a_limit_may_move_back_in_but_not_further_out(planner, control):
    lower, upper = limits(control)
    outside = np.array([upper[0] + 0.2, 0.0, 0.0, 0.0])
    planner.plan(outside, np.zeros(4), np.zeros(4), np.array([0.5, 0.0, 0.0, 0.0]))
    with pytest.raises(GoalError, match="joint 1"):     # moving out faster first, then back: beyond where it was
        planner.plan(outside, np.array([2.0, 0.0, 0.0, 0.0]), np.zeros(4), np.array([0.5, 0.0, 0.0, 0.0]))

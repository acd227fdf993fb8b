"""Tool poses and inverse kinematics (beltarmd.model.kinematics): round trips within the joint ranges,
unreachable poses refused with the reason."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.errors import GoalError
from beltarmd.model.kinematics import ToolKinematics


@pytest.fixture(scope="module")
def kin(arm):
    return ToolKinematics(arm)


def test_round_trip_within_the_ranges(kin, arm):
    rng = np.random.default_rng(3)
    for _ in range(8):
        q = rng.uniform(0.9 * arm.joint_lower_rad, 0.9 * arm.joint_upper_rad)
        pose = kin.tool_pose(q)
        solved = kin.inverse_kinematics(pose, q + 0.05)
        assert (solved >= arm.joint_lower_rad).all() and (solved <= arm.joint_upper_rad).all()
        np.testing.assert_allclose(kin.tool_pose(solved), pose, atol=1e-5)


def test_hanging_arm_pose(kin):
    x, z, pitch, roll = kin.tool_pose(np.zeros(4))
    assert (x, pitch, roll) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12) and z == pytest.approx(-kin.reach_m)


@pytest.mark.parametrize("tool, words", [([1.0, 0.0, 0.0, 0.0], "beyond the arm's reach"),
                                         ([0.0, 0.5, 0.0, 0.0], "within the joint ranges"),
                                         ([0.1, 0.1, float("nan"), 0.0], "4 finite numbers"),
                                         ([0.1, 0.1], "4 finite numbers")])
def test_unreachable_tool_goals_are_refused_with_the_reason(kin, tool, words):
    with pytest.raises(GoalError, match=words):
        kin.inverse_kinematics(tool, np.zeros(4))

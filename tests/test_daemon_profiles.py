"""goto profiles through the running daemon (embedded default, simulated arm): planned in the planner
process, tracked by the loop, figures in the reply and in status; the budget's fallback; refusals."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from beltarmd.client import Client
from beltarmd.control.goals import JerkLimitedMoves
from test_daemon_e2e import Daemon

PLAN_FIELDS = ("profile", "used", "planned_duration_s", "planning_ms", "predicted_motor_loss_J",
               "predicted_peak_motor_power_W", "fallback")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory, config):
    from conftest import DEFAULT_CONFIG
    tmp = tmp_path_factory.mktemp("beltarmd-profiles")
    path = tmp / "beltarm.yaml"                 # the default, with a planning budget generous for a busy machine
    path.write_text(f"extends: {DEFAULT_CONFIG}\nplanning: {{time_budget_s: 5.0, budget_fallback: smooth}}\n")
    d = Daemon(tmp, ("--config", str(path)))
    try:
        d.wait_for("READY=1", 90)
        yield d
    finally:
        d.kill()


@pytest.fixture(scope="module")
def client(daemon):
    with Client(daemon.endpoint, timeout_s=40.0, raise_refused=False) as c:
        assert c.enable()["ok"]
        yield c


def ready(client):
    """In HOLD, as the test before left it: any fault (the loop's own missed deadlines too) fails the test."""
    s = client.status()
    assert s["mode"] == "HOLD", (s["mode"], s["faults"])


def test_energy_goto_is_planned_tracked_and_reported(client, config):
    ready(client)
    goal = [0.4, -0.5, 0.6, 0.3]
    reply = client.goto(goal, profile="energy")
    assert reply["ok"], reply
    plan = reply["plan"]
    assert all(k in plan for k in PLAN_FIELDS)
    assert plan["used"] == "energy" and plan["fallback"] is None
    assert plan["predicted_motor_loss_J"] >= 0 and plan["predicted_peak_motor_power_W"] > 0
    assert plan["planning_ms"] > 0 and plan["max_motor_torque_Nm"] <= 6.0
    done = client.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
    assert done["state"] == "reached", done
    assert done["plan"] == plan                                      # status carries the plan too
    assert done["report"]["max_motor_torque_Nm"] <= 6.0 + 1e-9       # the commanded |zeta|, every tick
    np.testing.assert_allclose(client.status()["joint_angle"], goal, atol=config.safety.goal_tolerance_rad)


def test_time_goto_is_shorter_than_the_smooth_move(client, config):
    ready(client)
    start = np.array(client.status()["reference_joint_angle"])
    goal = np.array([-0.6, 0.4, -0.5, -0.4])
    smooth = JerkLimitedMoves(config.control).plan(start, np.zeros(4), np.zeros(4), goal).duration_s
    reply = client.goto(goal.tolist(), profile="time")
    assert reply["ok"] and reply["plan"]["used"] == "time", reply
    assert reply["plan"]["planned_duration_s"] < 0.8 * smooth
    done = client.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
    assert done["state"] == "reached", done
    assert done["report"]["max_motor_torque_Nm"] <= 6.0 + 1e-9


def test_impossible_energy_duration_falls_back_to_the_smooth_move(client):
    ready(client)
    goal = [0.0, 0.0, 0.0, 0.0]
    reply = client.goto(goal, profile="energy", duration_s=0.04)   # no torque-limited motion this fast
    assert reply["ok"], reply
    assert reply["plan"]["used"] == "smooth" and "budget_fallback: smooth" in reply["plan"]["fallback"]
    done = client.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
    assert done["state"] == "reached" and done["plan"]["used"] == "smooth", done


def test_bad_profiles_and_durations_are_refused(client):
    ready(client)
    for fields, words in (({"profile": "fastest"}, "profile must be one of"),
                          ({"profile": "time", "duration": 1.0}, "finds its own duration"),
                          ({"profile": "energy", "duration": -1.0}, "duration must be"),
                          ({"profile": 3}, "'profile' must be a str"),
                          ({"duration": "1"}, "'duration' must be a number")):
        r = client.request("goto", joint_angle=[0.1, 0.0, 0.0, 0.0], **fields)
        assert not r["ok"] and words in r["reason"], (fields, r)
    r = client.goto([0.0, 0.0, 0.0, 4.0], profile="energy")
    assert not r["ok"] and "outside its limits" in r["reason"]


def test_tool_goals_through_the_daemon(client, daemon, arm):
    ready(client)
    from beltarmd.model.kinematics import ToolKinematics
    kin = ToolKinematics(arm)
    q = np.array([0.5, -0.6, 0.4, 0.3])
    pose = kin.tool_pose(q)
    reply = client.goto(tool=pose, profile="energy")
    assert reply["ok"] and reply["plan"]["used"] == "energy", reply
    np.testing.assert_allclose(kin.tool_pose(reply["plan"]["joint_angle"]), pose, atol=1e-5)
    done = client.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
    assert done["state"] == "reached", done
    r = client.goto(tool=[1.0, 0.0, 0.0, 0.0])                     # smooth: solved in the planner too
    assert not r["ok"] and "beyond the arm's reach" in r["reason"]
    out = daemon.ctl("goto", "--tool", "0", "0.5", "0", "0", "--profile", "smooth")
    assert out.returncode == 1 and "within the joint ranges" in out.stderr, out
    done = client.goto(tool=kin.tool_pose(np.zeros(4)), wait=True, timeout_s=20)   # smooth, the default
    assert done["state"] == "reached" and done["plan"]["used"] == "smooth", done

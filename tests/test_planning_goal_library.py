"""The goal library: solved goals persisted under the trajectory directory, read back after a restart
as warm starts (the round trip), and ignored when they belong to another arm or knot."""
from __future__ import annotations

import numpy as np

from beltarmd.planning.goal_library import GoalLibrary, library_path
from beltarmd.planning.profiles import goal_planner

Q0 = np.array([0.2, 0.5, -0.3, 0.1])
QF = np.array([-0.6, 1.2, 0.4, -0.5])


def _config_in(write_config, tmp_path):
    from beltarmd.description.config import load_config
    trajectories = tmp_path / "trajectories"
    trajectories.mkdir()

    def edit(data):
        data["control"]["trajectory_dir"] = str(trajectories)
    return load_config(write_config(edit)), trajectories


def test_round_trip_warm_starts_a_restarted_planner(write_config, tmp_path):
    config, trajectories = _config_in(write_config, tmp_path)
    first = goal_planner(config, {"time_budget_s": 5.0}, persist=True)
    plan = first.plan(Q0, QF, "energy", 0.8)
    assert plan.used == "energy" and plan.extra["warm_start"] == "coarse"      # no goal remembered: coarse first
    assert first.persist() and not first.persist()            # written once; nothing new the second time
    path = library_path(trajectories)
    assert path.is_file() and path.parent.name == "goal-library"
    assert sorted(p.name for p in trajectories.glob("*.npz")) == []   # not a trajectory of the library

    # the memory read back is the memory written
    loaded = GoalLibrary(path, config.description_hash, first.knot_s).load()
    assert loaded.keys() == first._memory.keys()
    for key, entries in first._memory.items():
        for (ends, quintic, result), (ends2, quintic2, result2) in zip(entries, loaded[key]):
            np.testing.assert_array_equal(ends, ends2)
            np.testing.assert_array_equal(quintic, quintic2)
            for name in ("xs", "us", "gains"):
                np.testing.assert_array_equal(getattr(result, name), getattr(result2, name))
            assert result.cost == result2.cost

    # a restarted planner starts the same goal, and a nearby one, from the remembered plan
    again = goal_planner(config, {"time_budget_s": 5.0}, persist=True)
    repeat = again.plan(Q0, QF, "energy", 0.8)
    near = again.plan(Q0, QF + 0.05, "energy", 0.8)
    assert repeat.extra["warm_start"] == "repeat" and repeat.iterations == 0     # used as remembered
    assert repeat.extra["cost"] == plan.extra["cost"]
    np.testing.assert_array_equal(repeat.trajectory.motor_torque, plan.trajectory.motor_torque)
    assert near.extra["warm_start"] == "previous"
    cold = goal_planner(config, {"time_budget_s": 5.0}).plan(Q0, QF + 0.05, "energy", 0.8)
    assert cold.extra["warm_start"] == "coarse" and near.iterations < cold.iterations


def test_another_arm_or_a_broken_file_is_ignored(write_config, tmp_path):
    config, trajectories = _config_in(write_config, tmp_path)
    planner = goal_planner(config, {"time_budget_s": 5.0}, persist=True)
    planner.plan(Q0, QF, "energy", 0.8)
    planner.persist()
    path = library_path(trajectories)
    assert GoalLibrary(path, "another description", planner.knot_s).load() == {}
    assert GoalLibrary(path, config.description_hash, 2 * planner.knot_s).load() == {}
    path.write_bytes(b"not an npz file")
    assert GoalLibrary(path, config.description_hash, planner.knot_s).load() == {}
    restarted = goal_planner(config, {"time_budget_s": 5.0}, persist=True)
    assert restarted.plan(Q0, QF, "energy", 0.8).extra["warm_start"] == "coarse"


def test_an_unwritable_directory_costs_only_the_persistence(write_config, tmp_path):
    config, trajectories = _config_in(write_config, tmp_path)
    (trajectories / "goal-library").write_text("a file where the directory would be")
    planner = goal_planner(config, {"time_budget_s": 5.0}, persist=True)
    assert planner.plan(Q0, QF, "energy", 0.8).used == "energy"
    assert planner.persist() is False

"""Trajectory files: round trip, and each kind of bad file named by field."""
from __future__ import annotations

import json

import numpy as np
import pytest

from beltarmd.errors import TrajectoryFileError
from beltarmd.planning.library import (KEYS, Trajectory, TrajectoryLibrary, load_trajectory,
                                       save_trajectory)


def make(config, n=20, dt=1e-3):
    rng = np.random.default_rng(1)
    return Trajectory(time=np.arange(n + 1) * dt, joint_angle=rng.normal(size=(n + 1, 4)),
                      joint_velocity=rng.normal(size=(n + 1, 4)), joint_torque=rng.normal(size=(n, 4)),
                      motor_torque=rng.normal(size=(n, 4)), feedback_gain=rng.normal(size=(n, 4, 8)),
                      gain_space="actuation", meta={"description_hash": config.description_hash, "cost": 1.5})


def rewrite(path, **changes):
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    for k, v in changes.items():
        if v is None:
            del data[k]
        else:
            data[k] = v
    np.savez(path, **data)


def test_round_trip(tmp_path, config):
    traj = make(config)
    path = save_trajectory(tmp_path / "t.npz", traj)
    back = load_trajectory(path, config)
    for k in ("time", "joint_angle", "joint_velocity", "joint_torque", "motor_torque", "feedback_gain"):
        np.testing.assert_array_equal(getattr(back, k), getattr(traj, k))
    assert back.gain_space == "actuation" and back.meta == traj.meta
    assert back.dt == pytest.approx(1e-3) and back.duration_s == pytest.approx(0.02)
    assert back.state.shape == (21, 8)
    np.testing.assert_array_equal(back.feedforward, traj.motor_torque)
    with np.load(path) as f:
        assert set(f.files) == set(KEYS)
        assert json.loads(str(f["meta"]))["cost"] == 1.5


@pytest.mark.parametrize("change, field", [
    ({"feedback_gain": None}, "feedback_gain"),
    ({"joint_torque": np.zeros((19, 4))}, "joint_torque"),
    ({"feedback_gain": np.zeros((20, 4, 4))}, "feedback_gain"),
    ({"joint_velocity": np.full((21, 4), np.nan)}, "joint_velocity"),
    ({"time": np.r_[np.arange(20) * 1e-3, 0.05]}, "time"),
    ({"gain_space": np.array("motor")}, "gain_space"),
    ({"meta": np.array("{not json")}, "meta"),
    ({"motor_torque": np.array([["a"] * 4] * 20)}, "motor_torque"),
])
def test_bad_files_name_file_and_field(tmp_path, config, change, field):
    path = save_trajectory(tmp_path / "bad.npz", make(config))
    rewrite(path, **change)
    with pytest.raises(TrajectoryFileError) as err:
        load_trajectory(path, config)
    assert str(path) in str(err.value) and field in str(err.value)


def test_description_hash_must_match(tmp_path, config):
    traj = make(config)
    traj.meta["description_hash"] = "0" * 64
    path = save_trajectory(tmp_path / "other_arm.npz", traj)
    with pytest.raises(TrajectoryFileError, match="description_hash"):
        load_trajectory(path, config)
    assert load_trajectory(path).meta["description_hash"] == "0" * 64   # without a config: not checked


def test_not_a_trajectory_file(tmp_path, config):
    path = tmp_path / "junk.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(TrajectoryFileError, match="junk.npz"):
        load_trajectory(path, config)
    with pytest.raises(TrajectoryFileError, match="no such"):
        load_trajectory(tmp_path / "missing.npz", config)


def test_library_lists_and_loads(tmp_path, config):
    save_trajectory(tmp_path / "b.npz", make(config))
    save_trajectory(tmp_path / "a.npz", make(config, n=10))
    lib = TrajectoryLibrary(tmp_path, config)
    assert lib.names() == ["a", "b"]
    assert lib.load("a").n_intervals == 10
    assert lib.load(tmp_path / "b.npz").n_intervals == 20
    with pytest.raises(TrajectoryFileError, match=r"\['a', 'b'\]"):
        lib.load("c")
    assert TrajectoryLibrary(config=config).directory == config.trajectory_dir


def test_committed_library_files_load(config):
    lib = TrajectoryLibrary(config=config)
    expected = {"paper_actuation", "paper_joint", "fast_actuation_0p5s"}
    assert expected <= set(lib.names()), f"generate them with `beltarm plan --output` ({lib.directory})"
    for name in expected:
        traj = lib.load(name)
        assert traj.meta["converged"]
        assert np.abs(traj.state[-1] - np.r_[traj.meta["task"]["qf"], np.zeros(4)]).max() <= 1e-3
        assert (np.abs(traj.motor_torque) <= np.array(traj.meta["torque_limits_Nm"])).all()

"""`beltarm fmu build` and `beltarm fmu simulate` (rest state and open-loop trajectory replay)."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest
from fmpy.validation import validate_fmu

from beltarmd.cli.beltarm import main
from beltarmd.planning.library import Trajectory, save_trajectory
from beltarmd.plant import ensure_fmu


@pytest.fixture
def beltarm(capsys):
    """beltarm(*args, expect=0) -> (stdout, stderr) of the command run in this process."""
    def run(*args, expect=0):
        capsys.readouterr()
        code = main([str(a) for a in args])
        out = capsys.readouterr()
        assert code == expect, out.err
        return SimpleNamespace(stdout=out.out, stderr=out.err)
    return run


@pytest.fixture(scope="module")
def fmu(config):
    return ensure_fmu(config)


def hold_trajectory(arm, config, pose, seconds=0.5, dt=1e-3, compensate=True, digest=None) -> Trajectory:
    """A plan that holds ``pose``: motor torques S^-T g(pose) (or zero), joint angles constant."""
    n = int(round(seconds / dt))
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), np.asarray(pose))
    tau = np.tile(g if compensate else np.zeros(4), (n, 1))
    return Trajectory(time=np.arange(n + 1) * dt, joint_angle=np.tile(pose, (n + 1, 1)),
                      joint_velocity=np.zeros((n + 1, 4)), joint_torque=tau,
                      motor_torque=arm.transmission.motor_torques(tau), feedback_gain=np.zeros((n, 4, 8)),
                      gain_space="actuation",
                      meta={"description_hash": digest or config.description_hash})


def test_build_writes_a_valid_fmu(beltarm, tmp_path):
    out = tmp_path / "plant.fmu"
    proc = beltarm("fmu", "build", "--payload", "0.5", "--output", str(out), "--json")
    assert json.loads(proc.stdout)["fmu"] == str(out)
    assert validate_fmu(str(out)) == []
    bad = beltarm("fmu", "build", "--output", str(tmp_path / "plant.zip"), expect=2)
    assert "expected a file name ending in .fmu" in bad.stderr and "Traceback" not in bad.stderr


def test_simulate_rest_state(beltarm, fmu):
    out = json.loads(beltarm("fmu", "simulate", str(fmu), "--seconds", "0.2", "--json").stdout)
    assert out["steps"] == 200 and out["plan_difference_rad"] is None
    np.testing.assert_allclose(out["final"]["joint_angle"], 0.0, atol=1e-12)  # hanging down is at rest
    text = beltarm("fmu", "simulate", str(fmu), "--seconds", "0.05").stdout
    assert "rest state" in text and "joint_angle" in text


def test_simulate_replays_a_trajectory(beltarm, fmu, arm, config, tmp_path):
    pose = np.array([0.6, -0.4, 0.5, 0.2])
    held = save_trajectory(tmp_path / "hold.npz", hold_trajectory(arm, config, pose))
    dropped = save_trajectory(tmp_path / "drop.npz", hold_trajectory(arm, config, pose, compensate=False))
    png = tmp_path / "replay.png"
    out = json.loads(beltarm("fmu", "simulate", str(fmu), "--trajectory", str(held), "--plot", str(png),
                             "--json").stdout)
    assert out["steps"] == 500 and out["seconds"] == pytest.approx(0.5)
    hold_error = np.max(out["plan_difference_rad"]["max_abs"])
    assert 1e-6 < hold_error < 0.01  # the belts stretch under the load (the motors take it up), then it holds
    drop = json.loads(beltarm("fmu", "simulate", str(fmu), "--trajectory", str(dropped), "--json").stdout)
    assert np.max(drop["plan_difference_rad"]["max_abs"]) > 20 * hold_error
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_simulate_refuses_a_trajectory_of_another_arm(beltarm, fmu, arm, config, tmp_path):
    other = save_trajectory(tmp_path / "other.npz", hold_trajectory(arm, config, np.zeros(4), digest="0" * 64))
    proc = beltarm("fmu", "simulate", str(fmu), "--trajectory", str(other), expect=2)
    assert "another arm description" in proc.stderr and "Traceback" not in proc.stderr
    proc = beltarm("fmu", "simulate", str(tmp_path / "missing.fmu"), expect=2)
    assert "no such FMU" in proc.stderr

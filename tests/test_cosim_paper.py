"""`beltarm cosim`: the daemon's controller, tick by tick with the CAN codec in the path, against the FMU,
on the paper's actuation-space trajectory (Section VI-B)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

LIBRARY_TRAJECTORY = REPO / "config" / "trajectories" / "paper_actuation.npz"
# The paper's trajectory swings joint 1 by pi and joint 2 by 3.6 rad in 0.8 s: motors 1 and 2 turn at up to
# 107 and 135 rad/s, beyond the +-65 rad/s velocity field of the beltarm-6nm MIT type, which the daemon
# refuses. The co-simulation runs it on motors of the same type with a +-200 rad/s velocity field (the
# motor type's protocol ranges do not enter the dynamics or the description hash).
# An arm of 7-byte motors (bgkatz/motorcontrol since July 2023: voltage byte), as the flash names the ranges.
FAST_TYPE = {"firmware": "bgkatz-7", "P_MAX": 25.0, "V_MAX": 200.0, "KP_MAX": 500.0, "KD_MAX": 5.0,
             "I_MAX": 40.0, "KT": 0.2, "GR": 1.0}


def beltarm(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def paper_trajectory(tmp_path_factory):
    """The library's paper_actuation.npz, or the same task planned here with `beltarm plan` (2 s)."""
    if LIBRARY_TRAJECTORY.exists():
        return LIBRARY_TRAJECTORY
    path = tmp_path_factory.mktemp("trajectories") / "paper_actuation.npz"
    beltarm("plan", "--space", "actuation", "--output", path, "--quiet")
    return path


@pytest.fixture
def fast_motor_config(write_config):
    def edit(data):
        data["motor_types"] = {"beltarm-6nm-fast": FAST_TYPE}
        for motor in data["motors"]:
            motor["type"] = "beltarm-6nm-fast"
    return write_config(edit)


def test_cosim_tracks_the_paper_trajectory(paper_trajectory, fast_motor_config, tmp_path):
    png, mcap = tmp_path / "cosim.png", tmp_path / "cosim.mcap"
    proc = beltarm("cosim", "--config", fast_motor_config, "--trajectory", paper_trajectory, "--json",
                   "--plot", png, "--record", mcap)
    s = json.loads(proc.stdout.strip().splitlines()[-1])
    assert s["goal_state"] == "done" and s["faults"] == [] and s["truth"] is True
    assert s["ticks"] == 801                              # N = 800 intervals, every state measured
    # errors against the plant's truth (the compliant FMU), not the controller's own estimate
    assert s["rms_error_rad"] <= 5e-3
    assert s["final_error_rad"] <= 5e-3
    assert s["max_motor_torque_Nm"] <= 6.0 + 1e-9
    assert s["qp_failed_solves"] == 0 and 0 <= s["qp_active_ticks"] <= s["ticks"]
    assert s["real_time_factor"] > 0 and s["simulated_s"] == pytest.approx(s["session_ticks"] * 1e-3)
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 50_000

    # the recording of the co-simulation holds what the daemon's would
    from beltarmd.daemon.recorder import read_recording
    rec = read_recording(mcap)
    assert len(rec.state["seq"]) == s["session_ticks"] + 1          # + the tick that disables
    np.testing.assert_array_equal(np.diff(rec.state["seq"]), 1)
    assert [r["name"] for r in rec.events["request"]] == ["enable", "run", "disable"]
    assert all(r["reply"]["ok"] for r in rec.events["request"])
    # enable waits until every motor has answered validly for safety.enable_valid_reply_ticks: DISABLED first
    assert [m["mode"] for m in rec.events["mode"]] == ["DISABLED", "HOLD", "TRACKING", "HOLD", "DISABLED"]
    done = [g for g in rec.events["goal"] if g["state"] == "done"]
    assert len(done) == 1 and done[0]["report"]["rms_error_rad"] == pytest.approx(s["rms_error_rad"])
    assert len(rec.truth["joint_angle"]) == s["session_ticks"]


def test_cosim_is_deterministic(paper_trajectory, fast_motor_config):
    """Lock-step: the same run twice gives the same motor commands, whatever the machine's timing."""
    from beltarmd.plant.cosim import cosimulate
    from beltarmd.description.config import load_config
    from beltarmd.planning.library import load_trajectory

    config = load_config(fast_motor_config)
    trajectory = load_trajectory(paper_trajectory, config)
    a, b = (cosimulate(config, trajectory, seconds=0.35) for _ in range(2))
    assert a.ticks == b.ticks == 350
    np.testing.assert_array_equal(a.log.motor_torque_cmd, b.log.motor_torque_cmd)
    np.testing.assert_array_equal(a.log.joint_angle_true, b.log.joint_angle_true)
    assert (a.log.mode == 3).any()                       # it was tracking by then


def test_cosim_refused_run_is_a_user_error(paper_trajectory, fast_motor_config, tmp_path):
    """A run the daemon refuses (here: a 2 ms trajectory for the 1 kHz loop) is an error without traceback."""
    from dataclasses import replace

    from beltarmd.planning.library import load_trajectory, save_trajectory
    slow = tmp_path / "slow.npz"
    trajectory = load_trajectory(paper_trajectory)
    save_trajectory(slow, replace(trajectory, time=trajectory.time * 2.0))
    proc = beltarm("cosim", "--config", fast_motor_config, "--trajectory", slow, check=False)
    assert proc.returncode == 2, proc.stderr
    assert "run refused" in proc.stderr and "differs from the loop period" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cosim_bad_arguments(tmp_path):
    proc = beltarm("cosim", "--trajectory", tmp_path / "missing.npz", check=False)
    assert proc.returncode == 2 and "no such trajectory" in proc.stderr
    proc = beltarm("cosim", "--seconds", "0", check=False)
    assert proc.returncode == 2 and "--seconds" in proc.stderr

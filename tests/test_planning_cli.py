"""`beltarm plan` and `beltarm compare`: the command-line contract, and the Fig. 6 orderings on our arm."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from beltarmd.planning.library import load_trajectory
from conftest import REPO

PLAN_KEYS = {"solve_s", "iterations", "cost", "final_error", "max_motor_torque_Nm", "converged"}


def beltarm(*args):
    return subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *args], capture_output=True, text=True,
                          cwd=REPO)


def test_plan_json_and_output_file(tmp_path, config):
    out = tmp_path / "short.npz"
    proc = beltarm("plan", "--space", "joint", "--q0", "0", "1", "0", "0", "--qf", "-0.5", "0.5", "0.3", "0",
                   "--tf", "0.3", "--dt", "0.005", "--output", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(summary) == PLAN_KEYS
    assert summary["converged"] is True and summary["final_error"] <= 1e-3
    assert summary["max_motor_torque_Nm"] <= 6.0
    assert "iter" in proc.stderr and "cost" in proc.stderr and "alpha" in proc.stderr and "reg" in proc.stderr
    traj = load_trajectory(out, config)
    assert traj.gain_space == "joint" and traj.n_intervals == 60
    assert traj.meta["task"] == {"q0": [0, 1, 0, 0], "qf": [-0.5, 0.5, 0.3, 0], "tf": 0.3, "dt": 0.005}
    assert traj.meta["cost"] == pytest.approx(summary["cost"])
    assert traj.meta["ee_inertia_scale"] == config.robot.ee_inertia_scale


def test_plan_quiet_and_options(tmp_path):
    proc = beltarm("plan", "--space", "actuation", "--qf", "0.2", "1.7", "0.1", "0", "--tf", "0.2", "--dt", "0.005",
                   "--torque-limits", "off", "--ee-inertia-scale", "1", "--payload", "0", "--quiet", "--json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert set(json.loads(proc.stdout.splitlines()[-1])) == PLAN_KEYS


@pytest.mark.parametrize("args, message", [
    (["--tf", "0.8005"], "whole number"),
    (["--qf", "9", "0", "0", "0"], "qf[0]"),
    (["--config", "/nonexistent.yaml"], "nonexistent.yaml"),
])
def test_plan_user_errors(args, message):
    proc = beltarm("plan", *args)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_compare_table_orderings_and_plot(tmp_path):
    png = tmp_path / "fig6.png"
    proc = beltarm("compare", "--json", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    cases = json.loads(proc.stdout.strip().splitlines()[-1])["cases"]
    assert set(cases) == {"naive", "joint_ilqr", "actuation_ilqr"}
    for c in cases.values():
        assert set(c) == {"joint", "motor", "final_error"}
        assert set(c["joint"]) == set(c["motor"]) == {"peak_W", "loss_J"}
    assert png.read_bytes()[:4] == b"\x89PNG"
    naive, joint, act = cases["naive"], cases["joint_ilqr"], cases["actuation_ilqr"]
    assert joint["final_error"] <= 1e-3 and act["final_error"] <= 1e-3
    # Fig. 6: the naive motion has the highest peak power and loss, in both spaces
    for space in ("joint", "motor"):
        for key in ("peak_W", "loss_J"):
            assert naive[space][key] > max(joint[space][key], act[space][key])
    # mapped to motor space, the naive motion has a lower peak but a higher loss
    assert naive["motor"]["peak_W"] < naive["joint"]["peak_W"]
    assert naive["motor"]["loss_J"] > naive["joint"]["loss_J"]
    # actuation-space iLQR: the least motor loss, at a higher motor peak than joint-space iLQR
    assert act["motor"]["loss_J"] < joint["motor"]["loss_J"]
    assert act["motor"]["peak_W"] > joint["motor"]["peak_W"]
    figures = [c[s][k] for c in cases.values() for s in ("joint", "motor") for k in ("peak_W", "loss_J")]
    assert np.isfinite(figures).all()

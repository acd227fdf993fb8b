"""`beltarm plot FILE.mcap|FILE.npz`: what goes on the page, and the errors it reports."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from beltarmd.cli.beltarm import main
from beltarmd.cli.cmd_plot import RunData, reference_error, run_from_recording
from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.control.operating_modes import Mode
from beltarmd.daemon.recorder import Recorder
from beltarmd.control.record import StateMessage
from beltarmd.planning.library import Trajectory, save_trajectory
from conftest import REPO


def beltarm(*args):
    return subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO)


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.fixture
def small_trajectory(arm, tmp_path):
    """0.3 s of a sine on every joint (tau = 0: only the plan's shape matters to the plot)."""
    n, dt = 300, 1e-3
    t = np.arange(n + 1) * dt
    q = 0.2 * np.sin(2 * np.pi * t)[:, None] * np.array([1.0, -1.0, 0.5, 0.25])
    v = np.gradient(q, dt, axis=0)
    tau = np.zeros((n, 4)) + 0.5
    traj = Trajectory(time=t, joint_angle=q, joint_velocity=v, joint_torque=tau,
                      motor_torque=arm.transmission.motor_torques(tau), feedback_gain=np.zeros((n, 4, 8)),
                      gain_space="joint", meta={"description_hash": arm.config.description_hash})
    return save_trajectory(tmp_path / "sine.npz", traj)


def test_plot_a_trajectory_file(small_trajectory, tmp_path):
    out = tmp_path / "plan.png"
    proc = beltarm("plot", small_trajectory, "--output", out)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"wrote {out}"
    width, height = png_size(out)
    assert width > 1000 and height > 1000


def test_plot_a_recording_default_output_name(arm, config, tmp_path):
    """A recording of a HOLD that ends in a FAULT: the PNG lands beside the file, the data read back."""
    controller, r = Controller(arm), StateMessage()
    supervisor = GoalSupervisor(controller)
    rec = Recorder(config, supervisor)
    path = tmp_path / "hold.mcap"
    rec.start(path)
    t0 = time.monotonic_ns()
    supervisor.handle("enable", {})
    for k in range(200):
        if k == 150:
            supervisor.fault("test fault")
        r.joint_angle[:] = 0.01 * np.sin(k / 20.0)
        r.motor_velocity[:] = 2.0 * np.cos(k / 20.0)
        r.motor_torque_cmd[:] = [1.0, -2.0, 0.5, 7.0 if k == 100 else 0.1]
        r.motor_torque[:] = r.motor_torque_cmd
        r.stamp_ns[0], r.tick[0], r.mode[0], r.flags[0] = t0 + k * 1_000_000, k, controller.mode, 4
        r.seq[0] += 1
        r.jitter_us[0], r.compute_us[0], r.jitter_p99_us[0], r.compute_p99_us[0] = 3.0 + k % 5, 50.0, 5.0, 60.0
        rec.state(r.tobytes())
    rec.stop()
    proc = beltarm("plot", path)
    assert proc.returncode == 0, proc.stderr
    assert png_size(tmp_path / "hold.png")[0] > 1000

    data = run_from_recording(path)
    np.testing.assert_allclose(data.time, np.arange(200) * 1e-3, atol=1e-9)
    np.testing.assert_allclose(data.jitter_us, 3.0 + np.arange(200) % 5)
    assert data.joint_angle_true is None and data.reference_lead_s == pytest.approx(1e-3)
    assert (data.mode[:150] == Mode.HOLD).all() and (data.mode[150:] == Mode.FAULT).all()
    e = reference_error(data)
    assert e.what == "measured − planned"
    assert np.isnan(e.error_rad[150:]).all() and np.isfinite(e.error_rad[:149]).all()   # no reference in FAULT


def test_reference_error_uses_the_truth_at_the_reference_time():
    """The reference leads the state by the command delay: the error is taken where the reference is for."""
    t = np.arange(100) * 1e-3
    angle = np.column_stack([np.sin(10 * t)] * 4)
    ref = np.column_stack([np.sin(10 * (t + 1e-3))] * 4)          # theta_ref sampled one tick ahead
    data = RunData(title="", time=t, structure_matrix=np.eye(4), torque_limits_Nm=np.full(4, 6.0),
                   joint_angle_ref=ref, joint_angle=angle + 0.5, truth_time=t, joint_angle_true=angle,
                   motor_torque_cmd=np.zeros((100, 4)), motor_torque=None, motor_velocity=np.zeros((100, 4)),
                   mode=np.full(100, int(Mode.TRACKING)), reference_lead_s=1e-3)
    e = reference_error(data)
    assert e.what == "true − planned" and e.tracking.all()
    assert len(e.time) == 99                                       # the last reference is beyond the truth
    np.testing.assert_allclose(e.error_rad, 0.0, atol=1e-12)


@pytest.mark.parametrize("name, content, message", [
    ("missing.mcap", None, "no such file"),
    ("run.csv", b"t,theta\n", "expected a recording (.mcap) or a trajectory file (.npz)"),
    ("broken.mcap", b"\x89MCAP0\r\n garbage", "not a readable MCAP recording"),
    ("broken.npz", b"PK garbage", "not a readable .npz trajectory file"),
])
def test_plot_bad_input(tmp_path, capsys, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    assert main(["plot", str(path)]) == 2                          # a user error: message, no traceback
    assert message in capsys.readouterr().err


def test_plot_an_empty_recording(config, tmp_path, capsys):
    rec = Recorder(config)
    rec.start(tmp_path / "empty.mcap")
    rec.stop()
    assert main(["plot", str(tmp_path / "empty.mcap")]) == 2
    assert "fewer than two state messages" in capsys.readouterr().err

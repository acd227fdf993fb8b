"""What a user sees is true: the command line's help, refusals and exit codes, the client's waits, the
watch summary, and code nobody calls removed."""
from __future__ import annotations

from beltarmd.control.controller import Controller
from beltarmd.control.record import TickRecord
from beltarmd.control.tracking import TrajectoryTracker
from beltarmd.daemon.loop import LoopStats


def test_dead_code_is_gone():
    assert not hasattr(Controller, "wants_truth")
    assert not hasattr(TickRecord, "copy_from")
    assert not hasattr(LoopStats, "reset")
    assert not hasattr(TrajectoryTracker, "start_angle") and not hasattr(TrajectoryTracker, "start_velocity")


def test_plan_has_one_torque_limit_option(capsys):
    import json

    import pytest

    from beltarmd.cli.beltarm import main as beltarm
    base = ["plan", "--space", "actuation", "--qf", "0.2", "1.7", "0.1", "0", "--tf", "0.2", "--dt", "0.005",
            "--payload", "0", "--quiet", "--json"]
    assert beltarm(base + ["--torque-limit", "2.5"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["max_motor_torque_Nm"] <= 2.5 + 1e-9
    assert beltarm(base + ["--torque-limit", "off"]) == 0
    assert beltarm(base + ["--torque-limits", "off"]) == 0             # the former spelling still works
    capsys.readouterr()
    with pytest.raises(SystemExit):
        beltarm(base + ["--torque-limit", "-1"])
    assert "must be > 0" in capsys.readouterr().err
    help_text = _help(beltarm, ["plan"])
    assert "--torque-limit NM|motors|off" in help_text and "--torque-limits" not in help_text


def _help(main, argv) -> str:
    import contextlib
    import io

    import pytest
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(argv + ["--help"])
    return out.getvalue()


def test_plot_title_names_only_the_curves_drawn():
    import dataclasses

    import numpy as np

    from beltarmd.cli.cmd_plot import RunData, angles_title
    t = np.arange(10) * 1e-3
    d = RunData(title="", time=t, structure_matrix=np.eye(4), torque_limits_Nm=np.full(4, 6.0),
                joint_angle_ref=np.zeros((10, 4)), joint_angle=np.zeros((10, 4)), truth_time=None,
                joint_angle_true=None, motor_torque_cmd=np.zeros((10, 4)), motor_torque=None,
                motor_velocity=np.zeros((10, 4)), mode=np.zeros(10, int), reference_lead_s=1e-3)
    assert angles_title(d) == "joint angles: planned (wide), measured (thin)"        # no truth: not promised
    assert "true (dotted)" in angles_title(dataclasses.replace(d, truth_time=t, joint_angle_true=np.zeros((10, 4))))
    assert angles_title(dataclasses.replace(d, joint_angle=None)) == "joint angles: planned (wide)"


def test_help_texts_read_as_written():
    from beltarmd.cli.beltarmctl import main as beltarmctl
    from beltarmd.daemon.main import build_parser
    ctl = " ".join(_help(beltarmctl, ["status"]).split())
    assert "the this" not in ctl and "this client's certificate" in ctl and "the root CA certificate" in ctl
    daemon = " ".join(build_parser().format_help().split())
    assert "``" not in daemon and "beltarmd: the controller daemon" in daemon

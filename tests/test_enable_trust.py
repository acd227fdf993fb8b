"""Motors the daemon cannot trust are never enabled: the loop (lock-step, as beltarm cosim runs it) against the
simulated firmware, with silent and out-of-range motors, and estop -> reset -> enable from the end pose of
every library trajectory."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.control.modes import Mode
from beltarmd.planning.library import load_trajectory
from sim_support import LockStep


@pytest.fixture
def rig(config):
    rig = LockStep(config, [0.0, 0.0, 0.0, 0.0])
    yield rig
    rig.close()


def test_enable_waits_for_valid_replies_then_holds(rig):
    reply = rig.ask("enable")
    assert reply["ok"] and reply["mode"] == "HOLD"
    assert rig.bus.valid_ticks.min() >= 50


def test_the_voltage_byte_reaches_the_tick_record(rig):
    """7-byte replies (bgkatz-7): the supply voltage is in the record, so in the state stream and recordings."""
    rig.ticks(5)
    np.testing.assert_allclose(rig.loop.record.motor_voltage, rig.sim.supply_voltage_V, atol=0.2)
    rig.sim.supply_voltage_V = 21.5
    rig.ticks(3)
    np.testing.assert_allclose(rig.loop.record.motor_voltage, 21.5, atol=0.2)


def test_enable_refused_naming_a_silent_motor(config):
    rig = LockStep(config, [0.0, 0.0, 0.0, 0.0], reply_timeout_s=0.05)   # a silent motor costs the deadline
    try:
        rig.sim.set_faults({"silent_motors": [2]})
        rig.ticks(12)
        reply = rig.ask("enable")
        assert not reply["ok"] and "motor m3: no reply (none valid yet)" in reply["reason"], reply
        assert "m1" not in reply["reason"]                   # the others answer: not named
        assert rig.controller.mode is Mode.DISABLED
        health = rig.bus.reply_health(10)
        assert [h["trusted"] for h in health] == [True, True, False, True], health
        assert health[2]["reason"].startswith("no reply")
        assert health[0]["voltage_V"] == pytest.approx(24.0, abs=0.2)   # 7-byte replies: the voltage byte
    finally:
        rig.close()


def test_enable_refused_naming_rejected_replies_never_no_reply(rig):
    rig.sim.set_faults({"out_of_range_fraction": 1.0})
    rig.ticks(60)
    reply = rig.ask("enable")
    assert not reply["ok"] and "motor m1: replies at a rim" in reply["reason"], reply
    assert "no reply" not in reply["reason"]


@pytest.mark.parametrize("name", ["paper_joint", "paper_actuation", "fast_actuation_0p5s"])
def test_estop_reset_enable_from_the_end_pose_holds_or_refuses_with_the_reason(config, name):
    path = config.trajectory_dir / f"{name}.npz"
    if not path.exists():
        pytest.skip(f"{path} not in the library")
    q_end = load_trajectory(path, config).joint_angle[-1]
    rig = LockStep(config, q_end)
    try:
        assert rig.ask("enable")["mode"] == "HOLD"
        assert rig.ask("estop", {"reason": "test"})["mode"] == "FAULT"
        rig.ticks(int(1.5 * config["control"]["rate_hz"]))     # damping, motors off; the arm falls onto its stops
        truth = rig.sim.truth()["joint_angle"]
        assert np.isfinite(truth).all()
        assert rig.ask("reset")["mode"] == "DISABLED"
        reply = rig.ask("enable")
        if reply["ok"]:
            assert reply["mode"] == "HOLD"
            rig.ticks(300)
            assert rig.controller.mode is Mode.HOLD, rig.controller.modes.faults
        else:
            assert reply["reason"].startswith("motor ") and "enable needs valid replies" in reply["reason"], reply
    finally:
        rig.close()

"""Motors the daemon cannot trust are never enabled: the loop (lock-step, as beltarm cosim runs it) against the
compiled simulated arm, with silent and out-of-range motors, and estop -> reset -> enable from the end pose of
every library trajectory."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.description.config import load_config
from beltarmd.control.operating_modes import Mode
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


def test_the_voltage_byte_reaches_the_tick_record(rig, config, monkeypatch):
    """7-byte replies (bgkatz-7): the supply voltage is in the record, so in the state stream and recordings."""
    rig.ticks(5)
    np.testing.assert_allclose(rig.loop.motors.motor_voltage, config.sim.supply_voltage_V, atol=0.2)
    other = LockStep(load_config(config.path, overrides={"sim": {"supply_voltage_V": 21.5}}),   # another arm's supply
                      [0.0, 0.0, 0.0, 0.0])
    try:
        other.ticks(3)
        np.testing.assert_allclose(other.loop.motors.motor_voltage, 21.5, atol=0.2)
    finally:
        other.close()


def test_enable_refused_naming_a_silent_motor(config, monkeypatch):
    config = load_config(config.path, overrides={"safety": {"enable_wait_s": 0.1}})       # refused after 100 ticks of waiting
    rig = LockStep(config, [0.0, 0.0, 0.0, 0.0], reply_timeout_s=0.05)   # a silent motor costs the deadline
    try:
        rig.sim.set_faults({"silent_motors": [2]})
        rig.ticks(12)
        reply = rig.ask("enable")
        assert not reply["ok"] and "motor m3: no reply (none valid yet)" in reply["reason"], reply
        assert "m1" not in reply["reason"]                   # the others answer: not named
        assert rig.controller.mode is Mode.DISABLED
        health = [m.as_dict() for m in rig.bus.health(10).motors]
        assert [h["trusted"] for h in health] == [True, True, False, True], health
        assert health[2]["reason"].startswith("no reply")
        assert health[0]["voltage_V"] == pytest.approx(24.0, abs=0.2)   # 7-byte replies: the voltage byte
    finally:
        rig.close()


def test_enable_refused_naming_rejected_replies_never_no_reply(config, monkeypatch):
    config = load_config(config.path, overrides={"safety": {"enable_wait_s": 0.1}})
    rig = LockStep(config, [0.0, 0.0, 0.0, 0.0])
    try:
        _refused_naming_rejected_replies(rig)
    finally:
        rig.close()


def _refused_naming_rejected_replies(rig):
    rig.sim.set_faults({"out_of_range_fraction": 1.0})
    rig.ticks(60)
    reply = rig.ask("enable")
    assert not reply["ok"] and "motor m1: replies at a rim" in reply["reason"], reply
    assert "no reply" not in reply["reason"]


@pytest.mark.parametrize("name", ["paper_joint", "paper_actuation", "fast_actuation_0p5s"])
def test_estop_reset_enable_from_the_end_pose_holds_or_refuses_with_the_reason(config, name, monkeypatch):
    config = load_config(config.path, overrides={"safety": {"enable_wait_s": 0.1}})
    path = config.trajectory_dir / f"{name}.npz"
    if not path.exists():
        pytest.skip(f"{path} not in the library")
    q_end = load_trajectory(path, config).joint_angle[-1]
    rig = LockStep(config, q_end)
    try:
        assert rig.ask("enable")["mode"] == "HOLD"
        assert rig.ask("estop", {"reason": "test"})["mode"] == "FAULT"
        rig.ticks(int(1.5 * config.control.rate_hz))     # damping, motors off; the arm falls onto its stops
        truth = rig.sim.truth()["joint_angle"]
        assert np.isfinite(truth).all()
        assert rig.ask("reset")["mode"] == "DISABLED"
        reply = rig.ask("enable")
        if reply["ok"]:
            assert reply["mode"] == "HOLD"
            rig.ticks(300)
            assert rig.controller.mode is Mode.HOLD, rig.controller.mode_machine.faults
        else:
            assert reply["reason"].startswith("motor ") and "enable needs valid replies" in reply["reason"], reply
    finally:
        rig.close()


def test_ready_once_every_motor_answered_and_enable_waits_for_a_booting_motor(config):
    """A motor silent at first (booting) and answering a little later: the loop says "answering" only once
    every motor answered validly safety.enable_valid_reply_ticks ticks in a row, and an enable asked before
    that waits for it (safety.enable_wait_s, 2 s by default) instead of refusing."""
    assert config.safety.enable_wait_s == 2.0
    rig = LockStep(config, [0.0, 0.0, 0.0, 0.0], reply_timeout_s=0.05)
    called = []
    rig.loop.on_motors_answering = lambda: called.append(rig.loop.tick_count)
    try:
        rig.sim.set_faults({"silent_motors": [1]})
        rig.ticks(20)
        assert not rig.loop.motors_answering and not called
        request = rig.loop.request("enable")
        rig.ticks(300)                                          # 0.3 s: still waiting, not refused
        assert not request.done.is_set() and not rig.loop.motors_answering
        rig.sim.set_faults({"silent_motors": []})               # the motor has booted
        for _ in range(600):
            rig.ticks(1)
            if request.done.is_set():
                break
        assert request.reply["ok"] and request.reply["mode"] == "HOLD", request.reply
        assert rig.loop.motors_answering and len(called) == 1
        rig.ticks(10)
        assert len(called) == 1                                 # once
    finally:
        rig.close()

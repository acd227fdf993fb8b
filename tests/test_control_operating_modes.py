"""The mode state machine: allowed transitions, refusals with reasons, latched faults."""
import pytest

from beltarmd.control.operating_modes import Mode, ModeMachine, TRANSITIONS
from beltarmd.errors import GoalError


def test_normal_cycle():
    m = ModeMachine()
    assert m.mode is Mode.DISABLED and not m.motors_enabled
    assert m.apply("enable") is Mode.HOLD and m.motors_enabled
    assert m.apply("goto") is Mode.MOVING
    assert m.apply("goto") is Mode.MOVING          # retarget
    assert m.apply("finished") is Mode.HOLD
    assert m.apply("run") is Mode.TRACKING
    assert m.apply("finished") is Mode.HOLD
    assert m.apply("disable") is Mode.DISABLED


@pytest.mark.parametrize("request_, mode, words", [
    ("goto", Mode.DISABLED, "enable it first"),
    ("run", Mode.DISABLED, "enable it first"),
    ("goto", Mode.TRACKING, "being tracked"),
    ("enable", Mode.FAULT, "reset"),
    ("reset", Mode.HOLD, "nothing to reset"),
])
def test_refusals_say_why_and_change_nothing(request_, mode, words):
    m = ModeMachine()
    m.mode = mode
    with pytest.raises(GoalError, match=words):
        m.apply(request_)
    assert m.mode is mode


def test_fault_latches_until_reset():
    m = ModeMachine()
    m.apply("enable")
    m.apply("goto")
    m.apply("fault", "motor m2: no reply for 12 ticks")
    assert m.mode is Mode.FAULT and m.faults == ["motor m2: no reply for 12 ticks"]
    assert m.apply("disable") is Mode.FAULT        # disable does not clear a fault
    with pytest.raises(GoalError):
        m.apply("enable")
    assert m.apply("reset") is Mode.DISABLED and m.faults == []
    assert m.apply("enable") is Mode.HOLD


def test_estop_from_every_mode():
    for mode in Mode:
        m = ModeMachine()
        m.mode = mode
        assert m.apply("estop") is Mode.FAULT
        assert m.faults == ["estop"]


def test_safe_stop_ends_tracking_in_a_move():
    m = ModeMachine()
    m.mode = Mode.TRACKING
    assert m.apply("stop") is Mode.MOVING
    assert m.apply("finished") is Mode.HOLD


def test_unknown_request():
    with pytest.raises(GoalError, match="unknown request"):
        ModeMachine().apply("fly")
    assert set(TRANSITIONS) >= {"enable", "disable", "estop", "reset", "goto", "run"}

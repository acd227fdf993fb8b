"""The loop reaches the hardware through the Hardware interface only (beltarmd.io.hardware): MotorBus
implements it, and the loop runs enable, HOLD, a move, a silent motor's FAULT and a refused enable against
a double that refuses every other attribute."""
import numpy as np

from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.daemon.loop import ControlLoop
from beltarmd.daemon.realtime import LockStepClock
from beltarmd.io.can.motors import MotorBus
from beltarmd.io.hardware import Hardware, Health, MotorHealth
from daemon_fakes import RigidArmBus

INTERFACE = {"names", "read", "write", "flush", "enable", "disable", "health"}


def test_the_interface_is_what_motor_bus_and_the_double_implement():
    members = {n for n in vars(Hardware) if not n.startswith("_")} | set(Hardware.__annotations__)
    assert members == INTERFACE
    for cls in (MotorBus, RigidArmBus):
        assert all(callable(getattr(cls, n)) for n in INTERFACE - {"names"}), cls


class OnlyTheInterface:
    """The rigid-arm double seen through the interface alone: any other attribute is an AttributeError."""

    def __init__(self, inner):
        object.__setattr__(self, "_inner", inner)

    def __getattr__(self, name):
        if name not in INTERFACE:
            raise AttributeError(f"the loop asked the hardware for {name!r}, which the interface does not have")
        return getattr(object.__getattribute__(self, "_inner"), name)


def test_the_loop_needs_nothing_but_the_interface(arm):
    double = RigidArmBus(arm)
    loop = ControlLoop(GoalSupervisor(Controller(arm)), OnlyTheInterface(double), 1000.0, clock=LockStepClock())
    for _ in range(5):
        loop.tick()
    enable = loop.request("enable")
    for _ in range(20):
        loop.tick()
    assert enable.reply["ok"] and loop.controller.mode.name == "HOLD"
    goto = loop.request("goto", {"joint_angle": [0.2, 0.0, 0.0, 0.0]})
    for _ in range(1500):
        loop.tick()
    assert goto.reply["ok"] and loop.supervisor.goal.state in ("moving", "settling", "reached")
    double.silent.add(2)                         # motor m3 stops answering: FAULT naming it
    for _ in range(100):
        loop.tick()
    assert loop.controller.mode.name == "FAULT"
    assert "motor m3: no reply" in loop.controller.mode_machine.faults[-1]
    for _ in range(600):                         # the damping, then the motors off
        loop.tick()
    loop.request("reset")
    loop.tick()
    refused = loop.request("enable")             # m3 still silent: refused, naming it, once the wait is over
    for _ in range(3000):
        loop.tick()
        if refused.done.is_set():
            break
    assert refused.reply["ok"] is False and "motor m3: no reply" in refused.reply["reason"]


def test_health_names_each_untrusted_motor():
    health = Health(motors=(MotorHealth("m1", 50, None), MotorHealth("m2", 3, "valid replies for 3 ticks only",
                                                                      warming=True)),
                    buses={"can0": "ok"}, counters={"missing": [0, 2]})
    assert [(i, m.name) for i, m in health.untrusted()] == [(1, "m2")]
    assert health.motors[0].trusted and not health.motors[1].trusted
    assert health.motors[1].as_dict() == {"name": "m2", "trusted": False, "reason": "valid replies for 3 ticks only",
                                          "voltage_V": None, "temperature_C": None}
    assert np.isfinite(health.motors[0].valid_ticks)

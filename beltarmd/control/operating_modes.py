"""The daemon's modes and which request is allowed in which mode.

    DISABLED --enable--> HOLD --goto--> MOVING ----(move over)----> HOLD
                          |  --run---> TRACKING --(trajectory over)-> HOLD
    any --estop / fault--> FAULT (damping, then motors off) --reset--> DISABLED
    any --disable--> DISABLED (FAULT stays FAULT until reset)

:class:`ModeMachine` holds the mode and the latched faults and answers every request with the new mode
or a :class:`GoalError` that says why not; it decides nothing else (the controller does the work).
"""
from __future__ import annotations

from enum import IntEnum

from ..bounds import MAX_FAULTS, printable
from ..errors import GoalError


class Mode(IntEnum):
    """Numbered as in the state encoding (``beltarmd.io.zenoh_interface``)."""

    DISABLED = 0
    HOLD = 1
    MOVING = 2
    TRACKING = 3
    FAULT = 4


D, H, M, T, F = Mode.DISABLED, Mode.HOLD, Mode.MOVING, Mode.TRACKING, Mode.FAULT
_MOTORS_ON = frozenset((H, M, T))

# request -> {mode it is allowed in: mode it leads to}
TRANSITIONS: dict[str, dict[Mode, Mode]] = {
    "enable": {D: H, H: H, M: M, T: T},           # enabling an enabled arm changes nothing
    "disable": {D: D, H: D, M: D, T: D, F: F},    # a fault stays latched until reset
    "estop": {D: F, H: F, M: F, T: F, F: F},
    "fault": {D: F, H: F, M: F, T: F, F: F},      # detected by the daemon itself
    "reset": {D: D, F: D},
    "goto": {H: M, M: M},                         # a new goal replaces the one being moved to
    "run": {H: T, M: T},
    "finished": {M: H, T: H},                     # the move or trajectory is over
    "stop": {D: D, H: H, M: M, T: M, F: F},       # safe stop: tracking ends in a decelerating move
}

WHY_NOT = {
    (D, "goto"): "the arm is DISABLED: enable it first",
    (D, "run"): "the arm is DISABLED: enable it first",
    (F, "goto"): "the arm is in FAULT: reset, then enable",
    (F, "run"): "the arm is in FAULT: reset, then enable",
    (F, "enable"): "the arm is in FAULT: reset it first",
    (T, "goto"): "a trajectory is being tracked: wait for it to end (or disable/estop)",
    (T, "run"): "a trajectory is being tracked: wait for it to end (or disable/estop)",
    (H, "reset"): "nothing to reset: reset clears a FAULT (disable first to reset a running arm)",
    (M, "reset"): "nothing to reset while moving",
    (T, "reset"): "nothing to reset while tracking",
}


def transition(mode: Mode, request: str) -> Mode:
    """The mode ``request`` leads to from ``mode``, or GoalError with the reason it is refused."""
    targets = TRANSITIONS.get(request)
    if targets is None:
        raise GoalError(f"unknown request {request!r}; known: {sorted(TRANSITIONS)}")
    if mode not in targets:
        raise GoalError(WHY_NOT.get((mode, request), f"cannot {request} while {mode.name}"))
    return targets[mode]


class ModeMachine:
    """The mode and the latched faults (a list of reasons, newest last, at most :data:`MAX_FAULTS`: the
    first ones and the newest; ``faults_dropped`` counts those between, until ``reset``)."""

    def __init__(self):
        self.mode = Mode.DISABLED
        self.faults: list[str] = []
        self.faults_dropped = 0
        # the daemon's event log (beltarmd.daemon.events): must not block, it runs in the loop's tick
        self.on_change = None          # (old, new, request, reason) on a mode change, an estop or a fault
        self.on_note = None            # (kind, text): "goal_aborted"

    def allowed(self, request: str) -> Mode:
        """The mode ``request`` would lead to, or GoalError with the reason it is refused (nothing changes)."""
        return transition(self.mode, request)

    def apply(self, request: str, reason: str | None = None) -> Mode:
        """Make the transition (GoalError if not allowed); ``reason`` is latched for estop/fault."""
        new = self.allowed(request)
        if request in ("estop", "fault"):
            reason = printable(reason) if reason else None
            if len(self.faults) >= MAX_FAULTS:
                del self.faults[MAX_FAULTS // 2]
                self.faults_dropped += 1
            self.faults.append(reason or request)
        elif request == "reset":
            self.faults.clear()
            self.faults_dropped = 0
        old, self.mode = self.mode, new
        if self.on_change is not None and (new is not old or request in ("estop", "fault")):
            self.on_change(old, new, request, reason)
        return new

    def note(self, kind: str, text: str) -> None:
        """An event for the daemon's log that is not a mode change (a goal aborted)."""
        if self.on_note is not None:
            self.on_note(kind, text)

    @property
    def motors_enabled(self) -> bool:
        """Motors produce torque in HOLD, MOVING, TRACKING (FAULT damps first; the controller disables)."""
        return self.mode in _MOTORS_ON   # module constants: an enum attribute costs a lookup per tick

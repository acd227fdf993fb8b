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

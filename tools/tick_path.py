"""What one tick of the control loop passes through: files, objects and calls back into the loop.

    .venv/bin/python tools/tick_path.py [--json]

Runs the daemon's loop in lock-step against the simulated arm (``beltarmd.plant.cosim``: the real
``ControlLoop``, ``MotorBus`` over ``unixcan``, ``Controller``) through a session (HOLD, then the paper
trajectory: its approach and its tracking) and profiles one tick in each operating mode it reaches with
``sys.setprofile`` (the 50th tick of each; TRACKING's ruckig move to the start state as APPROACH; the
first tick that answers a request, the enable, as REQUEST):
every Python function called inside ``ControlLoop.tick`` from the package's production
modules (the simulated arm, ``beltarmd/sim`` and ``beltarmd/plant``, stands apart as hardware and is left
out). Per mode:

- ``files``: the production modules the tick's Python ran in; ``objects``: the distinct objects whose
  methods ran (``type name`` each, one per instance), ``classes`` their types;
- ``calls``: Python calls inside the tick; ``back_edges``: calls from another module back into
  ``daemon/loop.py`` (a callee calling the loop back) while the tick runs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

PACKAGE = REPO / "beltarmd"
APART = (PACKAGE / "sim", PACKAGE / "plant")          # the simulated hardware and the cosim harness


def production(filename: str) -> str | None:
    path = Path(filename).resolve()
    if PACKAGE not in path.parents or any(d in path.parents for d in APART):
        return None
    return str(path.relative_to(PACKAGE))


class TickProfile:
    def __init__(self):
        self.files, self.objects, self.calls, self.back_edges = set(), {}, 0, []

    def __call__(self, frame, event, arg):
        if event != "call":
            return
        where = production(frame.f_code.co_filename)
        if where is None:
            return
        self.calls += 1
        self.files.add(where)
        me = frame.f_locals.get("self")
        if me is not None:
            self.objects[id(me)] = type(me).__name__
        caller = frame.f_back
        if where == "daemon/loop.py" and caller is not None:
            origin = production(caller.f_code.co_filename)
            if origin is not None and origin != "daemon/loop.py":
                self.back_edges.append(f"{origin}:{caller.f_code.co_name} -> loop.py:{frame.f_code.co_name}")

    def summary(self) -> dict:
        return {"files": sorted(self.files), "n_files": len(self.files),
                "objects": sorted(self.objects.values()), "n_objects": len(self.objects),
                "classes": sorted(set(self.objects.values())), "n_classes": len(set(self.objects.values())),
                "calls": self.calls, "back_edges": sorted(set(self.back_edges))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from beltarmd.control.operating_modes import Mode
    from beltarmd.daemon.loop import ControlLoop
    from beltarmd.description.config import load_config
    from beltarmd.plant.cosim import cosimulate
    from beltarmd.planning.library import TrajectoryLibrary

    config = load_config()
    trajectory = TrajectoryLibrary(config=config).load("paper_actuation")
    profiles: dict[str, TickProfile] = {}
    seen: dict[str, int] = {}
    tick = ControlLoop.tick

    def profiled_tick(loop):
        mode = Mode(int(loop.command.mode[0])).name
        if mode == "TRACKING" and loop.controller.track_start_s is None:
            mode = "APPROACH"                       # the ruckig move to the trajectory's start
        seen[mode] = seen.get(mode, 0) + 1
        if loop.requests and "REQUEST" not in profiles:
            mode = "REQUEST"                        # the first tick that answers a request (the enable)
        elif seen[mode] != 50 or mode in profiles:  # a tick well inside the mode (its first ones start it)
            return tick(loop)
        profile = profiles[mode] = TickProfile()
        sys.setprofile(profile)
        try:
            return tick(loop)
        finally:
            sys.setprofile(None)

    ControlLoop.tick = profiled_tick
    try:
        cosimulate(config, trajectory, name="paper_actuation", settle_s=0.2, tail_s=0.2)
    finally:
        ControlLoop.tick = tick
    out = {mode: profiles[mode].summary() for mode in profiles}
    for mode, s in out.items():
        print(f"{mode:9s} {s['n_files']:2d} files, {s['n_objects']:2d} objects of {s['n_classes']:2d} classes, "
              f"{s['calls']:4d} calls, {len(s['back_edges'])} back-edges into the loop")
        print(f"          files: {', '.join(s['files'])}")
        print(f"          classes: {', '.join(s['classes'])}")
        for edge in s["back_edges"]:
            print(f"          back-edge: {edge}")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

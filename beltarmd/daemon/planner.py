"""The *planner process*: goals with a planned profile (``energy``, ``time``) are planned here.

Why a process: a plan is 10-200 ms of Python (iLQR, :mod:`beltarmd.planning.profiles`); in the control
process that Python would take the GIL from the 1 kHz loop. Like the gateway process (``gateway.py``) it runs
off the loop's core, started by the control process as ``python -m beltarmd.daemon.planner FD``.

The hops: gateway process -> control process (the query, as every query: admission, order with
the other requests) -> planner -> control process -> loop. The control process's request thread asks the
controller where the plan starts (the held pose, or the target of the move under way) and whether a goal
is allowed now, sends the request, and sleeps in ``recv`` (in C) until the plan comes; the loop then gets
a finished 1 ms trajectory to track exactly like a ``run`` (its acceptance is the only Python the plan
costs the control process). The channel is a SOCK_STREAM socket pair framed by
:class:`multiprocessing.connection.Connection` (a 2 s plan at 1 ms is ~1 MB: beyond one datagram).

Messages (frames of :mod:`.frames`: JSON with the arrays out of band): control -> planner ``{"id", "q0", "qf", "profile", "duration_s", "received_s", "tool"}``
(``tool``: (x, z, pitch, roll), solved here by inverse kinematics, ``beltarmd.model.kinematics``);
planner -> control ``{"summary": Plan.summary(), "arrays": {trajectory fields} | None, "meta",
"correction": (N, 4) | None}`` or ``{"error": reason}``, with the request's ``id`` (an answer that comes
after its goal was refused as late is dropped); first, once, ``{"ready": True}`` or
``{"error": ...}``. One request at a time (a lock): a goal that arrives while another plans waits for
it; the older one is then answered as replaced (the rules of today's goals: the newest goal wins).
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

from ..errors import BeltarmError, ConfigError, GoalError
from .frames import FrameError, pack, unpack

log = logging.getLogger("beltarmd")

STARTUP_TIMEOUT_S = 120.0       # imports (numpy, pinocchio) and one warm-up plan: seconds under emulation


PLANNER_NICE = 10               # the gateway and the simulator's Python beside it first: a query waits less
                                # for a plan computing on their core (the plan loses their few per cent)
CLOSE_TIMEOUT_S = 1.0           # the daemon's stop waits this long for the planner to end, then kills it (a
                                # planner still starting or planning would hold a SIGTERM'd daemon up)


class PlannerProcess:
    """The control process's handle on the planner process."""

    def __init__(self, config, loop_cpu: int | None = None):
        from .realtime import keep_off_core
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self.proc = subprocess.Popen([sys.executable, "-m", "beltarmd.daemon.planner", str(child.fileno())],
                                     pass_fds=[child.fileno()], stdin=subprocess.PIPE)
        child.close()
        try:
            keep_off_core(self.proc.pid, loop_cpu)
        except OSError as exc:
            log.warning("cannot keep the planner process off cpu %s (%s)", loop_cpu, exc)
        try:
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, PLANNER_NICE)
        except OSError as exc:
            log.warning("cannot lower the planner process's priority (%s)", exc)
        self.proc.stdin.write(pack({"config": config, "log_level": logging.getLogger().getEffectiveLevel()}))
        self.proc.stdin.close()
        self.conn = Connection(parent.detach())
        self.budget_s = config.planning.time_budget_s
        self.reply_timeout_s = config.planning.reply_timeout_s
        self._lock = threading.Lock()
        self._generation = 0
        self._generation_lock = threading.Lock()
        self.ready = False

    def wait_ready(self, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        if not self.conn.poll(timeout_s):
            self.close()
            raise ConfigError(f"the planner process did not start within {timeout_s:g} s (exit code {self.proc.poll()})")
        try:
            message = unpack(self.conn.recv_bytes())
        except (EOFError, OSError, FrameError):
            message = {"error": f"the planner process ended at start (exit code {self.proc.wait()})"}
        if "error" in message:
            self.close()
            raise ConfigError(message["error"])
        self.ready = True

    def plan(self, q0, qf, profile: str, duration_s, received_s: float, tool=None) -> dict:
        """The planner's answer (``summary``, ``trajectory`` or None, ``correction``); GoalError when it
        failed, is gone, or a newer goal arrived while this one waited or planned."""
        from ..planning.library import Trajectory
        with self._generation_lock:
            self._generation += 1
            mine = self._generation
        request = {"id": mine, "q0": list(map(float, q0)), "qf": None if qf is None else list(map(float, qf)),
                   "profile": profile, "duration_s": duration_s, "received_s": received_s, "tool": tool}
        with self._lock:
            if mine != self._generation:
                raise GoalError("replaced by a newer goal while waiting for the planner")
            try:
                self.conn.send_bytes(pack(request))
                end = time.monotonic() + self.reply_timeout_s
                while True:                   # a late answer to an earlier goal is dropped here
                    if not self.conn.poll(max(end - time.monotonic(), 0.0)):
                        raise GoalError("the planner did not answer in time; goal refused")
                    reply = unpack(self.conn.recv_bytes())
                    if reply.get("id") == mine:
                        break
            except (EOFError, OSError, FrameError) as exc:
                raise GoalError(f"the planner process is gone ({exc!r}); planned profiles are unavailable") from None
        if "error" in reply:
            raise GoalError(reply["error"])
        if mine != self._generation:
            raise GoalError("replaced by a newer goal while planning")
        arrays = reply.pop("arrays")
        reply["trajectory"] = None if arrays is None else Trajectory(**arrays, gain_space="actuation",
                                                                      meta=reply.pop("meta"))
        return reply

    def end(self) -> None:
        """Close the socket: the planner ends on its EOF (:meth:`close` then waits for it)."""
        try:
            self.conn.close()
        except OSError:
            pass

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """:meth:`end`, wait ``timeout_s``, then kill it: it holds nothing a kill loses (the goal library is
        written whole, by rename)."""
        self.end()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("the planner process did not end within %g s: killed", timeout_s)
            self.proc.kill()
            self.proc.wait()


def _answer(planner, kinematics, request: dict) -> dict:
    # the budget counts from the goal's receipt (CLOCK_MONOTONIC is the same clock in every process)
    started = time.perf_counter() - max(0.0, time.monotonic() - float(request["received_s"]))
    waited_ms = 1e3 * (time.perf_counter() - started)             # receipt -> here: the hops to the planner
    cpu_s = time.process_time()
    try:
        qf = request["qf"]
        if request.get("tool") is not None:           # a tool goal: joint angles first
            qf = kinematics.inverse_kinematics(request["tool"], request["q0"])
        plan = planner.plan(request["q0"], qf, request["profile"], request["duration_s"], started)
        correction = planner.correction(plan)
    except GoalError as exc:
        return {"error": str(exc)}
    traj = plan.trajectory
    arrays = None if traj is None else {k: getattr(traj, k) for k in (
        "time", "joint_angle", "joint_velocity", "joint_torque", "motor_torque", "feedback_gain")}
    summary = plan.summary()
    summary["joint_angle"] = [float(v) for v in qf]
    summary["planning_ms"] = 1e3 * (time.perf_counter() - started)   # correction and all, since receipt
    summary["planner_wait_ms"] = waited_ms
    summary["planner_cpu_ms"] = 1e3 * (time.process_time() - cpu_s)  # the CPU it got: the rest it waited for
    return {"summary": summary, "arrays": arrays, "meta": None if traj is None else traj.meta,
            "correction": correction}


def main(argv=None) -> int:
    """``python -m beltarmd.daemon.planner FD``: the spec (a frame) on stdin, the socket pair's end as FD."""
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the control process ends it by closing the socket
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn = Connection(int(argv[0]))
    spec = unpack(sys.stdin.buffer.read())
    logging.basicConfig(level=spec["log_level"], format="%(asctime)s beltarmd-planner %(levelname)s %(message)s")
    from .privileges import drop_privileges
    for step in drop_privileges():                    # planning needs neither capabilities nor real time
        log.debug("planner process: could not drop %s", step)
    try:
        from ..planning.profiles import goal_planner
        planner = goal_planner(spec["config"], persist=True)    # solved goals kept in the trajectory dir
        from ..model.kinematics import ToolKinematics
        kinematics = ToolKinematics(planner.physical)
        planner.plan(planner.lower * 0.0, planner.lower * 0.0 + 0.1, "energy")   # warm-up: caches, first calls
    except BeltarmError as exc:
        conn.send_bytes(pack({"error": f"planner: {exc}"}))
        return 2
    try:
        conn.send_bytes(pack({"ready": True}))
    except OSError:
        return 0                                      # the control process ended while this started
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return 0                                  # the control process closed: end
        try:
            request = unpack(data)
        except FrameError as exc:
            log.error("planner: a request that is not a frame (%s): ignored", exc)
            continue
        try:
            reply = _answer(planner, kinematics, request)
        except Exception as exc:                      # nothing may end the planner: the goal gets a reason
            log.exception("planning failed")
            reply = {"error": f"planner: internal error ({exc!r}); goal refused"}
        reply["id"] = request.get("id")
        try:
            conn.send_bytes(pack(reply))
        except OSError:
            return 0
        try:                                          # after the answer: off the goal's path
            planner.persist()
        except Exception:                             # a library that cannot be written costs warm starts only
            log.exception("goal library not written")


if __name__ == "__main__":
    sys.exit(main())

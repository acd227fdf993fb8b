"""``beltarmd``: the controller daemon. ``beltarmd check ...`` validates a configuration instead; ``beltarmd
probe ...`` and ``beltarmd calibrate ...`` bring the motors up (``beltarmd.daemon.bringup``).

``beltarmd`` with no arguments runs the embedded default: the 1 kHz loop, zenoh listening on ``local``
(a Unix socket in this user's private runtime directory: only this user's processes reach it), and the simulated arm (simulated motors + the plant FMU) as hardware: a child
process (``beltarm sim``, :class:`beltarmd.sim.process.SimProcess`) on the emulated CAN wires of the
``unixcan`` interface, which the daemon reaches through the same MotorBus and python-can calls as real
motors. ``--config FILE`` another description, ``--listen EP`` / ``--connect EP`` other endpoints,
``--sim off`` starts no simulator (buses as configured).

SIGTERM / SIGINT: safe stop (a jerk-limited stop, hold, motors off), then exit 0. Under systemd
(``config/beltarmd.service``, Type=notify) it sends READY=1 once the loop runs, WATCHDOG=1 at the loop's
pace and STOPPING=1 when it stops (``beltarmd.daemon.notify``).
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from pathlib import Path

from ..description.sections import ENABLE_REPLY_MARGIN_S
from ..errors import BeltarmError, GoalError

log = logging.getLogger("beltarmd")

GOAL_WATCH_S = 1.0            # the goal watch also looks this often (a restarted gateway process needs the record)
GATEWAY_RESTARTS = 5              # gateway processes restarted within GATEWAY_RESTART_WINDOW_S before the daemon stops
GATEWAY_RESTART_WINDOW_S = 60.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="beltarmd", description=__doc__.split("\n\n")[0].replace("``", ""),
                                epilog="`beltarmd check --help`: validate a configuration without starting; "
                                       "`beltarmd probe --help`, `beltarmd calibrate --help`: bring-up.")
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--listen", action="append", metavar="EP",
                   help="zenoh endpoint to listen on (repeatable; default: the config's zenoh.listen)")
    p.add_argument("--connect", action="append", metavar="EP", help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--sim", choices=("auto", "on", "off"), default="auto",
                   help="start the simulated arm (beltarm sim) as a child process (auto: when every bus is 'unixcan')")
    p.add_argument("--fmu", help="plant FMU for the simulated arm (default: built from the description)")
    p.add_argument("--adapter-latency-us", type=float, default=0.0, metavar="US",
                   help="simulated arm: what a (USB) CAN adapter adds each way (default 0)")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record the run to MCAP (start/stop at run time: the zenoh query `record`)")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not ask for SCHED_FIFO, pinning or locked memory")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def _endpoints_line(config, listen, connect) -> str:
    from ..io.zenoh_interface import resolve_endpoints
    z = config.zenoh
    listen, connect = listen or z.listen, connect or z.connect
    where = [f"listening on {', '.join(resolve_endpoints(listen, True))}"] if listen else []
    where += [f"connecting to {', '.join(connect)}"] if connect else []
    return f"zenoh ({z.mode}): {'; '.join(where) or 'no endpoints'}; keys beltarm/{config.arm_id}/..."


class Daemon:
    """Everything ``beltarmd`` runs, wired together; :meth:`run` blocks until a safe stop.

    Processes: this one (the loop, CAN), the gateway process (the zenoh session, ``beltarmd.daemon.gateway``),
    which forwards only the queries that passed admission, and with ``sim`` the simulated arm
    (``beltarm sim``: motors, plant, its own zenoh session for sim/truth and sim/faults).
    """

    def __init__(self, config, sim: bool, fmu=None, listen=None, connect=None, realtime: bool = True,
                 record=None, adapter_latency_us: float = 0.0):
        from ..control.controller import Controller
        from ..control.supervisor import GoalSupervisor
        from ..io.can.motors import MotorBus
        from ..model.arm import load_arm
        from ..planning.library import TrajectoryLibrary
        from .events import EventLog
        from .gateway import GatewayProcess
        from .planner import PlannerProcess
        from .loop import ControlLoop
        from .realtime import HELPERS_BELOW_LOOP, below_loop, fifo_for_other_threads, loop_core, threads_onto_core
        from .notify import Notifier
        from .recorder import Recorder

        self.config = config
        control = config.control
        self.realtime = ({"priority": control.realtime_priority, "cpu": control.cpu,
                          "lock_memory": control.lock_memory} if realtime else None)
        self.notifier = Notifier()
        self.library = TrajectoryLibrary(config=config)
        self.sim = None
        self._mappings = []                # prepared runs' file mappings, unmapped once unused (_unmap_released)
        self._stopping = threading.Event()  # ends the goal watch (close)
        self._goal_changed = threading.Event()   # set by the loop when the goal or its state changed
        self.bus = None
        self.recorder = None
        self.events = EventLog()
        # first: it starts while the rest is built (imports take seconds under emulation)
        loop_cpu = loop_core(control.cpu) if realtime else None
        self.gateway = GatewayProcess(config, listen=listen, connect=connect, loop_cpu=loop_cpu)
        self.planner = PlannerProcess(config, loop_cpu=loop_cpu)
        try:
            if sim:                                   # switched on now, answering once it has booted
                self.sim = self._start_sim(config, fmu, listen, connect, adapter_latency_us, loop_cpu)
            self.arm = load_arm(config)               # the physical arm (no planning inertia scaling)
            self.controller = Controller(self.arm)       # the law; goals: the supervisor
            self.supervisor = GoalSupervisor(self.controller)
            if self.sim is not None:
                self.sim.wait_ready()
            self.bus = MotorBus(config)
            for warning in self.bus.load_warnings:
                log.warning("%s", warning)
            if self.bus.calibration_refusal is not None:
                log.warning("enable will be refused: %s", self.bus.calibration_refusal)
            self.controller.mode_machine.on_change = self.events.on_mode_change
            self.controller.mode_machine.on_note = self.events.on_note
            self.loop = ControlLoop(self.supervisor, self.bus, control.rate_hz, control.reply_timeout_s,
                                    state_decimation=config.zenoh.state_decimation, notifier=self.notifier,
                                    spin_us=control.spin_us, send_phase_us=control.send_phase_us)
            self.recorder = Recorder(config, self.supervisor)
            self.loop.publish = self.recorder.tee(self.gateway.publish_state)
            if record:
                self.recorder.start(record)
            self.gateway.wait_ready()
            self.planner.wait_ready()
            log.info("%s", _endpoints_line(config, listen, connect))
            self.events.start()
            self.gateway.serve(self.events.observe(self.recorder.observe(self.answer)), self.client_gone,
                               self.gateway_lost, self.status)
            self.loop.on_goal_change = self._goal_changed.set
            self._goal_watch = threading.Thread(target=self._watch_goal, name="beltarm-goal", daemon=True)
            self._goal_watch.start()
            helpers = below_loop(self.realtime["priority"] if self.realtime is not None else 0, HELPERS_BELOW_LOOP)
            if helpers:
                fifo_for_other_threads(helpers)
            if loop_cpu is not None:              # but the reader: it answers estops
                threads_onto_core(loop_cpu, keep=(self.gateway.reader_id,))
        except BaseException:
            self.close()
            raise

    def _start_sim(self, config, fmu, listen, connect, adapter_latency_us, loop_cpu):
        """The simulated arm, started (:meth:`SimProcess.wait_ready`: answering on its wires): hardware that is
        switched on. Its zenoh session connects to this daemon's (first) listen endpoint, or where this
        daemon connects."""
        from ..sim.process import SimProcess
        from .realtime import keep_off_core
        z = config.zenoh
        listen = z.listen if listen is None else listen
        endpoints = listen[:1] if listen else (z.connect if connect is None else connect)
        from .realtime import SIM_BELOW_LOOP, below_loop
        priority = below_loop(self.realtime["priority"] if self.realtime is not None else 0, SIM_BELOW_LOOP)
        sim = SimProcess(config, fmu=fmu, connect=endpoints, adapter_latency_us=adapter_latency_us,
                         extra_args=["--realtime-priority", str(priority)])
        try:
            keep_off_core(sim.pid, loop_cpu)
        except OSError as exc:
            log.warning("cannot keep the simulated arm off cpu %s (%s)", loop_cpu, exc)
        return sim

    # ------------------------------------------------------------------ the gateway process's queries
    def answer(self, name: str, args: dict, received_s: float) -> dict:
        """A query forwarded by the gateway process (in one of its request threads), received at ``received_s``
        (CLOCK_MONOTONIC, for the goal's latency figures)."""
        from .prepare import read_prepared
        self._unmap_released()
        if name == "status":
            return self.status()
        if name == "goal":                  # what a client waiting for its goal polls: the goal record alone
            goal = self.supervisor.snapshot.goal
            return {"ok": True, "goal": goal.as_dict() if goal is not None else None}
        if name == "list":
            return {"ok": True, "trajectories": self.library.names(), "directory": str(self.library.directory)}
        if name == "record":
            return self.recorder.command(args)
        if name == "goto":
            return self._goto(args, received_s)
        if name == "enable" and self.bus.calibration_refusal is not None:
            return {"ok": False, "reason": f"enable: {self.bus.calibration_refusal}"}
        if name == "run":                   # prepared by the gateway process (beltarmd.daemon.prepare)
            refused = self.supervisor.cannot_run(args.get("feedback"))
            prepared = args.get("prepared")
            try:
                run = read_prepared(prepared, self.gateway.prepared_dir) if isinstance(prepared, str) else None
            except (OSError, BeltarmError) as exc:
                return {"ok": False, "reason": f"run: the prepared trajectory could not be read ({exc})"}
            if run is None:
                return {"ok": False, "reason": "run: the trajectory was not prepared (gateway process)"}
            self._mappings.append(run["mapping"])
            if refused:
                return {"ok": False, "reason": refused}
            args = {k: v for k, v in args.items() if k != "prepared"}
            args.update(trajectory=run["trajectory"], correction=run["correction"])
            try:                            # checked and its tracker built here, not in the loop's tick
                args = self.supervisor.prepare_run(args)
            except GoalError as exc:
                return {"ok": False, "reason": str(exc)}
        # an enable waits in the loop up to safety.enable_wait_s for the motors' valid replies
        timeout_s = self.config.safety.enable_reply_timeout_s if name == "enable" else ENABLE_REPLY_MARGIN_S
        return self.loop.post(name, {**args, "received_s": received_s}, timeout_s=timeout_s)

    def _watch_goal(self) -> None:
        """The goal's record to the gateway process whenever its id or state changed (the loop's
        ``on_goal_change`` sets ``_goal_changed``) and again after a gateway restart, so that the gateway
        answers the polls of waiting clients itself (``daemon.gateway``)."""
        last = None
        while not self._stopping.is_set():
            self._goal_changed.wait(GOAL_WATCH_S)
            self._goal_changed.clear()
            goal = self.supervisor.snapshot.goal
            now = None if goal is None else (goal.id, goal.state, self.gateway.restarts)
            if now != last:
                last = now
                self.gateway.publish_goal(goal.as_dict())

    def _unmap_released(self) -> None:
        """Unmap the prepared runs' files whose arrays the controller let go of. Here, in a request thread,
        and not where the last array is dropped (the loop's tick: unmapping megabytes of locked gains took
        it 1.5 ms); ``mmap.close`` unmaps without the GIL."""
        for mapping in list(self._mappings):
            try:
                mapping.close()
            except BufferError:                 # still in use (the run, or its goal's regulator)
                continue
            self._mappings.remove(mapping)

    def _goto(self, args: dict, received_s: float) -> dict:
        """A goto by its ``profile`` (default ``planning.default_profile``): smooth to the loop at once,
        energy/time planned in the planner process first (beltarmd.daemon.planner), then tracked."""
        from ..control.goals import validate_joint_goal
        from ..planning import PROFILES                 # not .profiles: scipy's import would stall the loop
        profile = args.get("profile") or self.config.planning.default_profile
        duration = args.get("duration")
        if profile not in PROFILES:
            return {"ok": False, "reason": f"goto: profile must be one of {list(PROFILES)}, got {profile!r}"}
        if duration is not None and not (isinstance(duration, (int, float)) and not isinstance(duration, bool)
                                         and 0 < duration < 1e3):
            return {"ok": False, "reason": f"goto: duration must be a number of seconds in (0, 1000), got {duration!r}"}
        if profile == "time" and duration is not None:
            return {"ok": False, "reason": "goto: the time profile finds its own duration (no duration)"}
        tool = args.get("tool")
        if (tool is None) == (args.get("joint_angle") is None):
            return {"ok": False, "reason": "goto: give either joint_angle (4 rad) or tool (x, z, pitch, roll)"}
        goal = {"joint_angle": args.get("joint_angle"), "client": args.get("client"), "deadman": args.get("deadman"),
                "received_s": received_s}
        if profile == "smooth" and tool is None:
            return self.loop.post("goto", {**goal, "duration_s": duration})
        c, law = self.supervisor, self.controller
        try:                                          # tool goals: inverse kinematics in the planner too
            target = None if tool is not None else validate_joint_goal(args.get("joint_angle"), law.lower, law.upper)
            planned = self.planner.plan(c.planned_goal_start(), target, profile, duration, received_s, tool)
        except GoalError as exc:
            return {"ok": False, "reason": str(exc)}
        summary = planned["summary"]
        goal["joint_angle"] = summary["joint_angle"]
        if summary["used"] == "refused":
            return {"ok": False, "reason": summary["fallback"], "plan": summary}
        if planned["trajectory"] is None:         # smooth (a tool goal), or the budget's fallback
            reply = self.loop.post("goto", {**goal, "plan": summary, "duration_s": duration})
        else:
            try:
                run = c.prepare_run({**goal, "trajectory": planned["trajectory"], "kind": "goto",
                                     "correction": planned["correction"], "plan": summary, "name": f"goto {profile}"})
            except GoalError as exc:
                return {"ok": False, "reason": str(exc), "plan": summary}
            reply = self.loop.post("run", run)
        return {**reply, "plan": summary} if reply.get("ok") else reply

    def client_gone(self, client: str) -> None:
        self.loop.post("client_gone", {"client": client}, timeout_s=0.5)

    def gateway_lost(self, exit_code) -> None:
        """The gateway process ended unasked: nobody could stop the arm remotely, so it is stopped here (FAULT,
        latched until an operator's ``reset``) and a new gateway process is started. When that fails, or
        after ``GATEWAY_RESTARTS`` within ``GATEWAY_RESTART_WINDOW_S``, the daemon stops (safe stop, exit code 1):
        the service manager restarts it (``Restart=on-failure``)."""
        reason = f"the zenoh gateway process ended (exit code {exit_code}): no remote stop possible"
        reply = self.loop.post("estop", {"reason": reason}, timeout_s=0.5)
        log.error("%s: arm stopped (%s)", reason, reply.get("mode", reply.get("reason")))
        now = time.monotonic()
        self._link_deaths = [t for t in getattr(self, "_link_deaths", []) if now - t < GATEWAY_RESTART_WINDOW_S]
        self._link_deaths.append(now)
        if len(self._link_deaths) <= GATEWAY_RESTARTS:
            try:
                self.gateway.restart()
            except BeltarmError as exc:
                log.error("the zenoh gateway process could not be restarted (%s)", exc)
            else:
                log.warning("zenoh gateway process restarted (%d in %g s); the arm stays in FAULT until a reset",
                            len(self._link_deaths), GATEWAY_RESTART_WINDOW_S)
                return
        self.gateway_failed = True
        log.error("the zenoh gateway process cannot be kept up: stopping (exit code 1)")
        self.notifier.stopping("the zenoh gateway process cannot be kept up")
        self.loop.request_stop()

    def status(self) -> dict:
        from ..control.record import FLAG_ENABLE, decode
        c, loop, snap = self.controller, self.loop, self.supervisor.snapshot
        goal = snap.goal.as_dict() if snap.goal is not None else None
        sent = self.gateway.last_state                # the newest state message the stream has (a dropped one
        rec = loop.message.snapshot() if sent is None else decode(sent)   # is not the stream's)
        health = self.bus.health(self.config.safety.enable_valid_reply_ticks)
        return {"ok": True, "arm_id": self.config.arm_id, "mode": snap.mode.name,
                "motors_on": bool(rec["flags"] & FLAG_ENABLE),
                "tick": int(rec["tick"]),
                **{name: rec[name].tolist() for name in (
                    "joint_angle", "joint_velocity", "motor_angle", "motor_velocity", "motor_torque",
                    "motor_torque_cmd", "reference_joint_angle")},
                "faults": list(snap.faults), "goal": goal, "loop": loop.stats.summary(),
                # "answering" once every motor has answered validly safety.enable_valid_reply_ticks ticks in
                # a row (the daemon logs "ready" then); before, "waiting" (motor_replies names each one's state)
                "motors": "answering" if loop.motors_answering else "waiting",
                "filter": {"ticks": c.filter.ticks, "active_ticks": c.filter.active_ticks,
                           "failed_solves": c.filter.failed_solves},
                "bus": health.buses, "missing_replies": health.counters["missing"],
                "bus_stats": health.counters, "gateway_messages_dropped": self.gateway.dropped,
                "gateway_restarts": self.gateway.restarts, "faults_dropped": snap.faults_dropped,
                "motor_replies": [m.as_dict() for m in health.motors],
                "realtime": loop.realtime, "simulated": self.sim is not None,
                "calibration": {"file": None if self.config.calibration_file is None else str(self.config.calibration_file),
                                "refusal": self.bus.calibration_refusal}}

    # ------------------------------------------------------------------ life cycle
    def run(self) -> int:
        def on_signal(signum, frame):
            self.notifier.stopping(f"stopping on {signal.Signals(signum).name}")
            self.events.post("info", f"stopping on {signal.Signals(signum).name}: safe stop")
            self.loop.request_stop()
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        rate = self.config.control.rate_hz
        def first_tick():                 # the loop runs (systemd: started); the motors may not answer yet
            self.notifier.ready(f"arm {self.config.arm_id} at {rate:g} Hz, waiting for the motors")
            self.events.post("info", f"loop running at {rate:g} Hz; waiting for every motor to answer")

        def motors_answering():           # ready: enable can be granted now
            self.notifier.status(f"ready: arm {self.config.arm_id} at {rate:g} Hz, every motor answering")
            self.events.post("ready", f"arm {self.config.arm_id}, loop at {rate:g} Hz, every motor answering")
        self.loop.on_first_tick = first_tick
        self.loop.on_motors_answering = motors_answering
        log.info("beltarmd: arm %s, %g Hz, %s", self.config.arm_id, rate,
                 "simulated arm" if self.sim is not None else "motors on CAN")
        self.loop.run(realtime=self.realtime)
        self.events.stop()
        log.info("beltarmd: stopped (%s)", "safe stop" if self.loop.stopped_cleanly else "loop ended")
        return 1 if getattr(self, "gateway_failed", False) else 0

    def close(self) -> None:
        if hasattr(self, "_stopping"):
            self._stopping.set()
            self._goal_changed.set()
        for process in (getattr(self, "planner", None), getattr(self, "gateway", None)):
            if process is not None:        # both asked to end first: their endings overlap, not add up
                try:
                    process.end()
                except Exception as exc:
                    log.warning("ending %s: %s", type(process).__name__, exc)
        for what, close in (("event log", getattr(self.events, "stop", None)),
                            ("recorder", getattr(self.recorder, "close", None)),
                            ("planner", getattr(getattr(self, "planner", None), "close", None)),
                            ("zenoh", getattr(self.gateway, "close", None)), ("CAN", getattr(self.bus, "close", None)),
                            ("simulator", getattr(self.sim, "close", None))):
            if close is not None:
                try:
                    close()
                except Exception as exc:   # closing must go on with the rest
                    log.warning("closing %s: %s", what, exc)
        self.notifier.close()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "check":
        from .check import main as check_main
        return check_main(argv[1:])
    if argv and argv[0] in ("probe", "calibrate"):
        from . import bringup
        return (bringup.probe_main if argv[0] == "probe" else bringup.calibrate_main)(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        from ..description.config import load_config
        config = load_config(args.config)
        sim = args.sim == "on" or (args.sim == "auto" and
                                   all(b.interface == "unixcan" for b in config.buses.values()))
        daemon = Daemon(config, sim, fmu=args.fmu, listen=args.listen, connect=args.connect,
                        realtime=not args.no_realtime, record=args.record,
                        adapter_latency_us=args.adapter_latency_us)
    except BeltarmError as exc:
        print(f"beltarmd: error: {exc}", file=sys.stderr)
        return 2
    try:
        return daemon.run()
    finally:
        daemon.close()


if __name__ == "__main__":
    sys.exit(main())

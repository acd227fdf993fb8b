"""Lock-step co-simulation: the daemon's control loop, tick by tick, against the plant FMU (``beltarm cosim``).

What runs is what ``beltarmd`` runs, with the CAN codec and the wire in the path: the same
:class:`~beltarmd.daemon.loop.ControlLoop` ticks (motor commands encoded into MIT frames on ``unixcan``
nodes, the replies decoded and checked, joint state, fault checks, requests,
:class:`~beltarmd.control.controller.Controller` with its OSQP torque filter) against the simulated arm
the daemon runs (:class:`~beltarmd.sim.host.SimHost`: the emulated wires, the motors' firmware, the plant
FMU integrated to each command's end on the wire). Only the clock differs
(:class:`~beltarmd.daemon.realtime.LockStepClock`): a tick starts as soon as the previous one is done, its
commands are stamped with the tick's deadline, and the simulated arm's clock moves to the next tick only
once they are sent: the real-time run on an ideal host, deterministic, as fast as the machine allows
(real-time factor = simulated time / wall time). Replies carry the wire's (simulated) times.

The scenario is a daemon session: ``enable`` (HOLD at the plant's start pose, by default the trajectory's
start), ``settle_s`` of HOLD, ``run`` the trajectory (ruckig approach to its start state, then tracking),
``tail_s`` of HOLD at its end, ``disable``. The requests go through the loop's own request queue, so they
are answered inside a tick exactly where the daemon answers zenoh's requests.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from ..control.operating_modes import Mode
from ..control.record import FLAG_LIMIT_ACTIVE
from ..control.tracking import trajectory_correction
from ..daemon.loop import ControlLoop, Request
from ..daemon.realtime import LockStepClock
from ..errors import BeltarmError
from ..io.can.motors import MotorBus
from ..model.arm import load_arm
from ..planning.library import Trajectory
from ..sim.truth import N_VALUES, RESIDUAL_WINDOW_S

LOCKSTEP_START_NS = 1_000_000_000_000   # the lock-step clock's start (s 1000): the same in every run, so is every
                                        # rounding of its times
REPLY_TIMEOUT_S = 1.0       # lock-step: every reply comes; a missing one shows as a 1 s stall, not a fault


@dataclass
class CosimLog:
    """Per tick (K ticks): controller time and the quantities the plot and the report use."""

    time: np.ndarray               # (K,) s, controller time of the tick
    mode: np.ndarray               # (K,) Mode values
    joint_angle: np.ndarray        # (K, 4) rad, the controller's estimate theta
    joint_angle_ref: np.ndarray    # (K, 4) rad, the reference theta_ref (planned) at time + reference_lead_s
    joint_angle_true: np.ndarray   # (K, 4) rad, the plant's truth at the tick
    motor_velocity: np.ndarray     # (K, 4) rad/s, measured mu_dot
    motor_torque_cmd: np.ndarray   # (K, 4) Nm, zeta commanded
    motor_torque: np.ndarray       # (K, 4) Nm, zeta measured (the motors' replies)
    limit_active: np.ndarray       # (K,) bool, the torque filter had a limit active
    compute_us: np.ndarray         # (K,) us, state in -> commands out
    reference_lead_s: float = 0.0  # the controller samples its reference where its command acts: t + d T

    @classmethod
    def empty(cls, ticks: int, reference_lead_s: float) -> "CosimLog":
        z4 = lambda: np.zeros((ticks, 4))  # noqa: E731
        return cls(np.zeros(ticks), np.zeros(ticks, dtype=np.uint8), z4(), z4(), z4(), z4(), z4(), z4(),
                   np.zeros(ticks, dtype=bool), np.zeros(ticks), reference_lead_s)

    def truncated(self, ticks: int) -> "CosimLog":
        return CosimLog(**{k: v[:ticks] if isinstance(v, np.ndarray) else v for k, v in self.__dict__.items()})


@dataclass
class CosimResult:
    report: dict                   # the controller's run report (errors against the plant's truth)
    log: CosimLog
    ticks: int
    simulated_s: float
    wall_s: float
    qp_active_ticks_total: int     # the filter's count over the whole session (HOLD and approach included)
    qp_failed_solves: int
    faults: list = field(default_factory=list)
    goal_state: str = ""
    goal_reason: str | None = None
    goal_angle: np.ndarray | None = None   # (4,) rad, the trajectory's final pose

    @property
    def real_time_factor(self) -> float:
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("inf")

    def summary(self) -> dict:
        """The figures ``beltarm cosim --json`` prints."""
        log = self.log
        track = log.mode == Mode.TRACKING
        return {**self.report, "goal_state": self.goal_state, "goal_reason": self.goal_reason,
                "faults": self.faults, "session_ticks": self.ticks, "simulated_s": self.simulated_s,
                "wall_s": self.wall_s, "real_time_factor": self.real_time_factor,
                "qp_active_ticks_session": self.qp_active_ticks_total, "qp_failed_solves": self.qp_failed_solves,
                "tracking_ticks": int(track.sum()),
                "max_motor_torque_session_Nm": float(np.abs(log.motor_torque_cmd).max()) if self.ticks else 0.0,
                "compute_p50_us": float(np.percentile(log.compute_us, 50)) if self.ticks else 0.0,
                "compute_p99_us": float(np.percentile(log.compute_us, 99)) if self.ticks else 0.0,
                **self.residual_vibration()}

    def residual_vibration(self) -> dict:
        """Peak Euclidean deviation (rad) of the plant's true joint angles from the goal, from 0.1 s to 0.5 s
        after the trajectory's end (RESIDUAL_WINDOW_S); NaN when the run did not end or the tail is shorter."""
        log, rate = self.log, 1.0 / (self.log.time[1] - self.log.time[0]) if self.ticks > 1 else 1.0
        tracking = np.flatnonzero(self.log.mode == Mode.TRACKING)
        if self.goal_state != "done" or not len(tracking) or self.goal_angle is None:
            return {"residual_vibration_rad": float("nan")}
        end = tracking[-1] + 1                        # the tick at t_N (its state ended the run)
        lo, hi = (end + int(round(w * rate)) for w in RESIDUAL_WINDOW_S)
        if hi >= self.ticks:
            return {"residual_vibration_rad": float("nan")}
        deviation = np.linalg.norm(log.joint_angle_true[lo:hi + 1] - self.goal_angle, axis=1)
        return {"residual_vibration_rad": float(deviation.max())}


class _LockStepHost:
    """The compiled simulated arm (``beltarmd.sim.host``) on the co-simulation's clock.

    Before each collect the host's clock moves to the tick's time (the first tick: one period on and back,
    its commands went out just before), so that the replies to the commands sent are on the wire, decided
    as the real-time wire decides them, with the plant integrated to each command's end; what the tick
    sends after its collect waits for the next tick's clock. The truth of a tick
    is the plant at its replies' samples (``sim.truth``: the mean of the four motors' last samples)."""

    def __init__(self, host, clock: LockStepClock, period_s: float, q0):
        self.host, self.clock, self.period_s = host, clock, period_s
        self.samples = np.zeros((4, N_VALUES))         # per motor its last sample (sim.truth.FIELDS)
        self.samples[:, 1:5] = q0
        self.latest = None                             # the last truth record
        self._out = None
        self._first = True

    def advance(self) -> None:
        now = self.clock.now_s()
        if self._first:       # the loop's first tick sends, then collects: its replies are a period on
            self._first = False
            self.host.set_clock(now + self.period_s, REPLY_TIMEOUT_S)
        self.host.set_clock(now, REPLY_TIMEOUT_S)   # what this tick sends next waits for the next tick
        records = self.host.read_truth()
        for record in records:
            if record[-1] >= 0:
                self.samples[int(record[-1])] = record
        if len(records):
            self.latest = records[-1]
        if self._out is not None:
            self._out[:] = self.joint_angle()

    def joint_angle(self) -> np.ndarray:
        return self.samples[:, 1:5].mean(axis=0)

    def __call__(self, out) -> bool:
        """The loop's ``truth(out)`` as its commands go out: ``out`` is filled once their replies are in."""
        self._out = out
        return True


class _LockStepMotorBus(MotorBus):
    """The motor layer of the co-simulation: each read first lets the simulated arm reach the tick."""

    def __init__(self, config, buses, lockstep: _LockStepHost, **kwargs):
        super().__init__(config, buses, **kwargs)
        self._lockstep = lockstep

    def read(self, deadline: float, expect=None):
        self._lockstep.advance()
        return super().read(deadline, expect)


def cosimulate(config, trajectory: Trajectory, *, name: str = "trajectory", fmu_path=None, seconds=None,
               settle_s: float = 0.2, tail_s: float = 0.6, start_at_trajectory: bool = True,
               feedback: str | None = None, record=None) -> CosimResult:
    """Run the scenario of the module docstring; ``seconds`` caps the simulated time (s); ``feedback``
    ("pd", "ilqr", "none") replaces the config's ``control.tracking_feedback`` for this run.

    ``record`` (FILE.mcap): record the state messages, requests, goals, modes and the plant's truth as the
    daemon does (:class:`~beltarmd.daemon.recorder.Recorder`), stamped in simulated time.
    """
    from ..control.controller import Controller
    from ..control.supervisor import GoalSupervisor
    from ..daemon.recorder import Recorder
    from ..io.can.unixcan import UnixCanBus
    from ..sim.host import SimHost

    rate = config.control.rate_hz
    dt = 1.0 / rate
    q0 = trajectory.joint_angle[0] if start_at_trajectory else config.sim.initial_joint_angles_rad
    longest_s = settle_s + trajectory.duration_s + tail_s + 10.0   # 10 s: more than any approach takes
    max_ticks = int(round((seconds if seconds is not None else longest_s) * rate))
    arm = load_arm(config)
    correction = trajectory_correction(config, arm, trajectory)
    runtime_dir = tempfile.mkdtemp(prefix="beltarm-cosim-")
    clock = LockStepClock(LOCKSTEP_START_NS)
    host = SimHost(config, fmu_path=fmu_path, interface="unixcan", initial_joint_angles=list(map(float, q0)),
                   runtime_dir=runtime_dir)
    buses, recorder = {}, None
    try:
        host.start()
        for bus_name, bus_config in config.buses.items():
            buses[bus_name] = UnixCanBus(bus_config.channel, bus_config.bitrate, runtime_dir=runtime_dir,
                                         on_wire=False, clock=clock.now_s)
        host.set_clock(clock.now_s(), REPLY_TIMEOUT_S)   # from now on only the co-simulation moves it
        lockstep = _LockStepHost(host, clock, dt, np.asarray(q0, float))
        controller = Controller(arm)
        supervisor = GoalSupervisor(controller)
        bus = _LockStepMotorBus(config, buses, lockstep, stamp_offset_s=0.0)
        recorder = Recorder(config, supervisor, source="cosim") if record is not None else None
        loop = ControlLoop(supervisor, bus, rate, reply_timeout_s=REPLY_TIMEOUT_S,
                           publish=recorder.state if recorder else None, truth=lockstep, clock=clock,
                           send_phase_us=config.control.send_phase_us)
        if recorder is not None:
            recorder.start(record)
        log = CosimLog.empty(max_ticks, controller.lookahead_s)
        requests = []                               # (name, args to record, Request) until answered
        enable = _ask(loop, requests, "enable", {})
        run = None                                  # the run request, once sent
        run_over = False
        stop_at = max_ticks                         # the tick after which the session ends
        settle_ticks, tail_ticks = int(round(settle_s * rate)), int(round(tail_s * rate))
        started = time.perf_counter()
        k = 0
        while k < stop_at:
            loop.tick()
            log.joint_angle_true[k] = lockstep.joint_angle()   # the plant at this tick's replies
            stamp_ns = int(loop.timing.stamp_ns[0])
            _log_tick(log, k, k * dt, loop)
            if recorder is not None:
                if lockstep.latest is not None:
                    recorder.truth(lockstep.latest.astype("<f8").tobytes(), stamp_ns)
                _record_answered(requests, recorder, stamp_ns)
            k += 1
            if run is None and k >= settle_ticks and enable.done.is_set():   # (enable waits for trusted replies)
                if not enable.reply["ok"]:
                    raise BeltarmError(f"co-simulation: enable refused: {enable.reply['reason']}")
                run = _ask(loop, requests, "run", {"trajectory": trajectory, "name": name,
                                                   "correction": correction, "feedback": feedback},
                           recorded={"trajectory": name, "feedback": feedback})
            elif run is not None and run.reply is not None and not run_over:
                if not run.reply["ok"]:
                    raise BeltarmError(f"co-simulation: run refused: {run.reply['reason']}")
                if controller.mode is Mode.FAULT or supervisor.goal.state in ("done", "aborted"):
                    run_over = True
                    stop_at = min(max_ticks, k + tail_ticks)
        wall = time.perf_counter() - started
        goal = supervisor.goal                      # as the session left it (the disable aborts an unfinished run)
        goal_state, goal_reason = (goal.state, goal.reason) if goal is not None else ("", None)
        _ask(loop, requests, "disable", {})
        loop.tick()
        stamp_ns = int(loop.timing.stamp_ns[0])
        if recorder is not None:
            _record_answered(requests, recorder, stamp_ns)
        report = dict(goal.report) if goal is not None and goal.report else {}
        return CosimResult(report=report, log=log.truncated(k), ticks=k, simulated_s=k * dt, wall_s=wall,
                           qp_active_ticks_total=controller.filter.active_ticks,
                           qp_failed_solves=controller.filter.failed_solves, faults=list(controller.mode_machine.faults),
                           goal_state=goal_state, goal_reason=goal_reason,
                           goal_angle=np.array(trajectory.joint_angle[-1], float))
    finally:
        if recorder is not None:
            recorder.close()
        for b in buses.values():
            b.shutdown()
        host.stop()
        shutil.rmtree(runtime_dir, ignore_errors=True)


def _ask(loop: ControlLoop, requests: list, name: str, args: dict, recorded: dict | None = None) -> Request:
    """Queue a request for the next tick; ``recorded``: its args as a recording shows them (JSON-able)."""
    request = loop.request(name, args)
    requests.append((name, args if recorded is None else recorded, request))
    return request


def _record_answered(requests: list, recorder, stamp_ns: int) -> None:
    """Record the requests answered in this tick, as the daemon records zenoh's requests."""
    for item in [r for r in requests if r[2].done.is_set()]:
        name, args, request = item
        recorder.request(name, args, request.reply, stamp_ns)
        requests.remove(item)


def _log_tick(log: CosimLog, k: int, t: float, loop: ControlLoop) -> None:
    """Tick ``k`` (controller time ``t``) from the loop's records (the law's estimate and command, the
    loop's motor state and timing)."""
    estimate, command, motors = loop.estimate, loop.command, loop.motors
    log.time[k] = t
    log.mode[k] = command.mode[0]
    log.joint_angle[k] = estimate.joint_angle
    log.joint_angle_ref[k] = command.reference_joint_angle
    log.motor_velocity[k] = motors.motor_velocity
    log.motor_torque_cmd[k] = command.motor_torque_cmd
    log.motor_torque[k] = motors.motor_torque
    log.limit_active[k] = bool(command.flags[0] & FLAG_LIMIT_ACTIVE)
    log.compute_us[k] = loop.timing.compute_us[0]

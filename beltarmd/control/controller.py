"""One control tick without any I/O: joint state -> mode logic -> controller -> torque filter -> zeta.

:class:`Controller` is what the daemon's loop calls once per tick and what it hands the requests to, both
from the loop's own thread. Per tick ``estimate(inp)`` reads the tick's measured state from the tick
record ``inp`` (:class:`~beltarmd.control.record.TickRecord`: motor state, freshness, the simulator's
truth, the tick's time) into the joint state; the loop then hands it the tick's requests and faults
(``handle``, ``fault``); ``control(out)`` writes everything it decides into ``out`` (joint state,
reference, desired joint torques, the full MIT command of every motor, mode, goal id, flags). ``step(inp,
out)`` is both, for a tick without requests; ``inp`` and ``out`` may be the same record. Nothing else goes
in or out per tick. The controller
keeps its own state between ticks (mode machine, move, run, reference, estimate) in private preallocated
arrays laid out like the record's output rows, which it hands over with one block copy.

Per mode (tau = desired joint torques, Nm):
  DISABLED  zeta = 0, motors off
  HOLD      tau = g(theta) + Kp (theta_hold - theta) - Kd theta_dot
  MOVING    tau = ID(theta_ref, theta_dot_ref, theta_ddot_ref) + Kp (theta_ref - theta) + Kd (...)
            along a ruckig move; at its end HOLD at the goal
  TRACKING  first a ruckig move to the trajectory's start state (as MOVING), then
            u = u_ff[k] + K[k] (x_ref[k] - x) in the trajectory's space; at its end HOLD at its final pose
  FAULT     tau = -D theta_dot for ``damping_time_s``, then zeta = 0, motors off, until reset

Transport delay: a tick reads the replies to the last tick's commands, computes, then sends (MIT motors
answer each command with their state when it arrives), so the state a command is computed from is a
period old when the command acts. With ``control.command_delay_ticks`` = d the controller
works at the time its command will act, t + d T: references are sampled there and the state is
predicted there (theta + d T theta_dot), so a tracked trajectory is not followed d ticks late.
Run reports compare the state measured at t (the simulator's truth when given) with the reference at t.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from ..bounds import printable
from ..errors import GoalError
from ..model.arm import Arm
from ..planning.library import Trajectory
from . import FEEDBACKS
from .filter import TorqueFilter
from .goals import Move, JerkLimitedMoves, validate_joint_goal
from .operating_modes import Mode, ModeMachine
from .record import (CONTROLLER_FLAGS, FLAG_ENABLE, FLAG_FAULT, FLAG_LIMIT_ACTIVE, FLAG_REPLY_MISSING, FLAG_TRUTH,
                     N_MOTORS, OUTPUT_ROWS, TickRecord)
from .tracking import BeltStateFeedback, GravityCompensation, JointPD, JointStateEstimator, TrajectoryTracker

N = N_MOTORS
# the modes as module constants: on Python 3.11 an enum member's attribute lookup (HOLD) costs
# microseconds, several times per tick
DISABLED, HOLD, MOVING, TRACKING, FAULT = Mode.DISABLED, Mode.HOLD, Mode.MOVING, Mode.TRACKING, Mode.FAULT


class GoalState(enum.StrEnum):
    """Where a goal is (its value is what replies, the goal record and logs say)."""

    MOVING = "moving"               # goto: along its ruckig move or planned trajectory
    APPROACHING = "approaching"     # run: the ruckig move to the trajectory's start state
    TRACKING = "tracking"           # run: along the trajectory
    SETTLING = "settling"           # at the end, in HOLD, until within the goal tolerance (or the settle time)
    REACHED = "reached"             # goto: settled within safety.goal_tolerance_rad
    NOT_REACHED = "not_reached"     # goto: not within it after safety.goal_settle_time_s
    DONE = "done"                   # run: tracked to its end and settled (its report is complete)
    ABORTED = "aborted"             # stopped, replaced, faulted or its client gone (``reason``)


GOAL_UNDER_WAY = frozenset({GoalState.MOVING, GoalState.APPROACHING, GoalState.TRACKING, GoalState.SETTLING})


@dataclass
class Goal:
    """The latest goto/run: what was asked and how it went (``state``: :class:`GoalState`)."""

    id: int
    kind: str                   # "goto" | "run"
    target: list
    state: GoalState
    client: str | None = None   # dead-man: the goal stops when this client's liveliness token goes
    name: str | None = None     # trajectory name for run
    received_s: float | None = None       # CLOCK_MONOTONIC (s) when the daemon got the request
    accepted_s: float = 0.0               # CLOCK_MONOTONIC (s) of the tick that accepted it
    first_motion_s: float | None = None   # CLOCK_MONOTONIC (s): the deadline of the tick whose command moves first
    report: dict | None = None  # run: the tracking figures once over
    reason: str | None = None   # not_reached / aborted: why
    plan: dict | None = None    # goto with a planned profile: the planner's figures (profiles.Plan.summary)

    def as_dict(self) -> dict:
        """The record as a dict for a reply or a log, without deep copies (``report`` and ``plan`` are
        complete when they are set and never changed after): answered from other threads in tens of
        microseconds, as the loop's process must (its GIL is the loop's)."""
        out = dict(self.__dict__)
        out["target"] = list(self.target)
        return out


def _deadman(args) -> str | None:
    """The client whose disappearance stops the goal: only one that asked (``"deadman": true``); a
    fire-and-forget goal (no flag) completes and holds whoever sent it."""
    return str(args["client"]) if args.get("deadman") and args.get("client") else None


@dataclass
class RunProgress:
    """Per-tick errors of a tracked trajectory (preallocated at acceptance)."""

    tracker: TrajectoryTracker
    error: np.ndarray           # (N+1, 4) rad, theta - theta_ref
    ticks: int = 0
    qp_active_ticks: int = 0
    max_motor_torque_Nm: float = 0.0
    truth: bool = True
    gravity: bool = False       # PD-only baseline: add g(theta) (no feed-forward to carry gravity)
    extra: dict = field(default_factory=dict)


class Controller:
    def __init__(self, arm: Arm):
        cfg = arm.config
        control, safety = cfg.control, cfg.safety
        self.arm = arm
        self.dt_s = 1.0 / control.rate_hz
        self.safety = safety
        self.lookahead_s = control.command_delay_ticks * self.dt_s
        self.mode_machine = ModeMachine()
        self.moves = JerkLimitedMoves(control)
        self.lower, self.upper = arm.joint_lower_rad, arm.joint_upper_rad
        self.estimator = JointStateEstimator(arm.transmission, arm.K_mu, control.deflection_compensation,
                                             control.velocity_filter_hz, self.dt_s)
        self._S = np.ascontiguousarray(arm.transmission.S)
        self.motor_damping = np.asarray(control.motor_damping_Nms_rad, dtype=float)
        self.motor_stiffness = np.asarray(control.motor_stiffness_Nm_rad, dtype=float)
        self._holds = bool(self.motor_stiffness.any())
        self.tracking_feedback = control.tracking_feedback
        self.tracking_feedforward = control.tracking_feedforward
        self._motor_names = [m.name for m in cfg.motors]
        self._motor_types = [m.type for m in cfg.motors]
        self._motor_ranges = [cfg.motor_types[t] for t in self._motor_types]
        self.dynamics = GravityCompensation(arm.model)
        self.pd = JointPD(control.hold_kp_Nm_rad, control.hold_kd_Nms_rad)
        self.damping = np.asarray(control.damping_kd_Nms_rad, dtype=float)
        self.damping_time_s = control.damping_time_s
        self.filter = TorqueFilter(arm.transmission.S, arm.torque_limits_Nm, control.filter_joint_weight,
                                   control.filter_regularization, control.torque_rate_limit_Nm_s, self.dt_s)
        # the controller's own state, as the record's output rows (handed over with one block copy)
        self._out = np.zeros((len(OUTPUT_ROWS), N))
        (self.theta, self.theta_dot, self.theta_pred, self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref,
         self.tau_des, self.motor_angle_cmd, self.motor_velocity_ref, self.motor_kp, self.motor_kd,
         self.zeta_cmd) = self._out               # views (the MIT command: p_des, v_des, kp, kd, t_ff)
        self._reference_rows = self._out[3:6]       # theta_ref, theta_dot_ref, theta_ddot_ref: ruckig's output
        assert OUTPUT_ROWS[3:6] == ("reference_joint_angle", "reference_joint_velocity", "reference_joint_acceleration")
        # read per tick: attributes, not dict look-ups
        self._path_tolerance_rad = safety.path_tolerance_rad
        self._goal_tolerance_rad = safety.goal_tolerance_rad
        # the tick's input (views into the record given to step; valid during step and the requests it answers)
        self.mu, self.mu_dot, self.zeta_measured, self.theta_true = (np.zeros(N) for _ in range(4))
        self.truth_valid = False
        self.state_fresh = True                     # every motor replied this tick
        self.hold_angle = np.zeros(N)
        self.hold_regulator = None                  # a finished belt_lqr run holds its goal with its own regulator
        self.limit_active = False
        self._work = np.zeros(N)
        self._zero = np.zeros(N)
        # what is going on
        self.move: Move | None = None
        self.move_start_s = 0.0
        self.run: RunProgress | None = None
        self.track_start_s: float | None = None
        self.fault_start_s = 0.0
        self.goal: Goal | None = None
        self._goal_ids = 0
        self._last_goal_s = -math.inf
        self._settle_until_s = 0.0
        self.shutting_down = False
        self.now_s = 0.0                             # controller time (s): one period per tick
        self.wall_s = None                           # CLOCK_MONOTONIC of the tick's deadline (s), from the loop

    # ------------------------------------------------------------------ requests (loop thread)
    @property
    def mode(self) -> Mode:
        return self.mode_machine.mode

    @property
    def motors_on(self) -> bool:
        """Whether the motors should be enabled (FAULT keeps them on while it damps)."""
        if self.mode is FAULT:
            return self.now_s - self.fault_start_s < self.damping_time_s
        return self.mode_machine.motors_enabled

    def handle(self, name: str, args: dict) -> dict:
        """Answer one request: a reply dict with ``ok`` and either the outcome or ``reason``."""
        method = getattr(self, f"_request_{name}", None)
        if method is None:
            return {"ok": False, "reason": f"unknown request {name!r}"}
        try:
            return {"ok": True, **method(args or {})}
        except GoalError as exc:
            return {"ok": False, "reason": str(exc)}

    def _request_enable(self, args):
        was = self.mode
        self.mode_machine.apply("enable")
        if was is DISABLED:
            self._hold_here()
            self.filter.reset(self.zeta_measured)
            self.estimator.reset()
        return {"mode": self.mode.name}

    def _request_disable(self, args):
        self._abort_goal("disabled")
        self.mode_machine.apply("disable")
        self.hold_regulator = None
        self.move = None
        self.run = None
        self.track_start_s = None
        return {"mode": self.mode.name}

    def _request_estop(self, args):
        self.fault(printable(args.get("reason") or "estop"))
        return {"mode": self.mode.name}

    def _request_reset(self, args):
        if self.mode is FAULT and self.motors_on:
            raise GoalError("still damping after the fault: reset again in a moment")
        self.mode_machine.apply("reset")
        return {"mode": self.mode.name}

    def _check_goal_rate(self):
        if self.now_s - self._last_goal_s < 1.0 / self.safety.goal_rate_limit_hz:
            raise GoalError(f"too many goals: at most {self.safety.goal_rate_limit_hz:g} per second "
                            f"(safety.goal_rate_limit_hz)")

    def _request_goto(self, args):
        self.mode_machine.allowed("goto")                  # wrong state: refused before anything else
        if self.shutting_down:
            raise GoalError("the daemon is stopping")
        self._check_goal_rate()
        target = validate_joint_goal(args.get("joint_angle"), self.lower, self.upper)
        move = self.moves.plan(self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref, target,
                                 minimum_duration_s=args.get("duration_s"))
        # accepted: from here on nothing can fail
        self._abort_goal("replaced by a new goal")
        self.mode_machine.apply("goto")
        self._start_move(move)
        self.goal = self._new_goal("goto", target, GoalState.MOVING, _deadman(args), received_s=args.get("received_s"))
        self.goal.plan = args.get("plan")
        return {"goal_id": self.goal.id, "duration_s": move.duration_s}

    def planned_goal_start(self) -> np.ndarray:
        """Where a planned goto starts, at rest: the held pose, or the target of the move under way (the
        approach finishes it); GoalError when a goto would be refused now. Read by a request thread
        before planning (``_request_run`` checks again when the plan arrives)."""
        self.mode_machine.allowed("goto")
        if self.shutting_down:
            raise GoalError("the daemon is stopping")
        self._check_goal_rate()
        move = self.move
        return (move.target_rad if self.mode is MOVING and move is not None else self.hold_angle).copy()

    def cannot_run(self, feedback) -> str | None:
        """Why a run would be refused whatever its trajectory (wrong mode, goal rate, feedback), or None.
        A cheap pre-check for other threads (loading a trajectory and its feed-forward correction take
        milliseconds); ``_request_run`` decides."""
        try:
            self.mode_machine.allowed("run")
            self._check_goal_rate()
        except GoalError as exc:
            return str(exc)
        if feedback is not None and feedback not in FEEDBACKS:
            return f"run: feedback must be one of {FEEDBACKS}, got {feedback!r}"
        return None

    def prepare_run(self, args) -> dict:
        """What a run needs that does not depend on the arm's state now: the trajectory checked against the
        limits, the motors' ranges and the period, its tracker built, its record preallocated (GoalError
        naming what is wrong). Any thread may call it (it reads only the arm's fixed data): the daemon does,
        before it hands the run to the loop, so that the tick accepting the run only plans the approach
        (built in the tick, this took 0.7 ms of its time). Returns ``args`` with ``"prepared_run"``."""
        trajectory: Trajectory = args["trajectory"]  # loaded and checked by the caller (file I/O is not for this thread)
        validate_joint_goal(trajectory.joint_angle[0], self.lower, self.upper, "trajectory start")
        out_of_limits = (trajectory.joint_angle < self.lower) | (trajectory.joint_angle > self.upper)
        if out_of_limits.any():
            k, i = np.argwhere(out_of_limits)[0]
            raise GoalError(f"trajectory leaves joint {i + 1}'s limits at t = {trajectory.time[k]:.3f} s "
                            f"({trajectory.joint_angle[k, i]:.4f} rad)")
        self._check_motor_ranges(trajectory)
        if abs(trajectory.dt - self.dt_s) > 1e-9:
            raise GoalError(f"trajectory step {trajectory.dt * 1e3:g} ms differs from the loop period "
                            f"{self.dt_s * 1e3:g} ms")
        feedback = args.get("feedback") or self.tracking_feedback
        feedforward = bool(args.get("feedforward", self.tracking_feedforward))
        if feedback not in FEEDBACKS:
            raise GoalError(f"run: feedback must be one of {FEEDBACKS}, got {feedback!r}")
        note = None
        if feedback == "belt_lqr" and (trajectory.belt is None or not feedforward):   # fall back, and say so
            note = ("belt_lqr needs the trajectory file's belt-aware gains (belt_*; add them with "
                    "`beltarm belt-gains NAME`): tracking with pd" if trajectory.belt is None
                    else "belt_lqr includes its feed-forward: with feedforward off, tracking with pd")
            feedback = "pd"
        if feedback == "belt_lqr":
            tracker = BeltStateFeedback(trajectory, self.arm.transmission, self.arm.torque_limits_Nm)
            tracker.bind(self)      # mu, mu_dot, zeta_cmd (the command going out), theta, state_fresh per tick
        gain = None if feedback == "ilqr" else (np.hstack([np.diag(self.pd.kp), np.diag(self.pd.kd)])
                                                if feedback == "pd" else np.zeros((N, 2 * N)))
        if feedback != "belt_lqr":
            tracker = TrajectoryTracker(trajectory, self.arm.transmission,
                                        use_feedforward=feedforward, feedback_gain=gain,
                                        correction=args.get("correction"))
        record = RunProgress(tracker, np.zeros((trajectory.n_intervals + 1, N)),
                           gravity=feedback == "pd" and not feedforward)
        record.extra = {"feedforward": feedforward, "feedback": feedback,
                        "feedforward_correction": feedforward and args.get("correction") is not None}
        if note:
            record.extra["feedback_note"] = note
        return {**args, "prepared_run": (record, note)}

    def _request_run(self, args):
        self.mode_machine.allowed("run")
        if self.shutting_down:
            raise GoalError("the daemon is stopping")
        self._check_goal_rate()
        if "prepared_run" not in args:
            args = self.prepare_run(args)
        record, note = args["prepared_run"]
        trajectory = record.tracker.trajectory
        approach = self.moves.plan(self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref,
                                     np.asarray(trajectory.joint_angle[0], float), trajectory.joint_velocity[0],
                                     what="approach to the trajectory start")
        self._abort_goal("replaced by a new goal")
        self.mode_machine.apply("run")
        self._start_move(approach)
        self.run = record
        self.track_start_s = None
        self.goal = self._new_goal(args.get("kind", "run"), trajectory.joint_angle[-1].tolist(), GoalState.APPROACHING,
                                   _deadman(args), received_s=args.get("received_s"),
                                   name=args.get("name"))
        self.goal.plan = args.get("plan")        # a planned goto: tracked as a run (beltarmd.daemon.planner)
        reply = {"goal_id": self.goal.id, "approach_s": approach.duration_s, "duration_s": trajectory.duration_s}
        if note:
            reply["feedback_note"] = note
        return reply

    def _check_motor_ranges(self, trajectory: Trajectory) -> None:
        """The motors' protocol ranges (MIT p/v fields) must cover the trajectory in motor space: beyond
        them a reply is saturated and the state unknown."""
        S_T = self.arm.transmission.S_T
        for name, values, key in (("angle", trajectory.joint_angle @ S_T, "p_range"),
                                  ("velocity", trajectory.joint_velocity @ S_T, "v_range")):
            for j, lo, hi in ((j, *getattr(self._motor_ranges[j], key)) for j in range(N)):
                worst = values[:, j].min() if -values[:, j].min() > values[:, j].max() else values[:, j].max()
                if not lo < worst < hi:
                    raise GoalError(f"trajectory needs motor {self._motor_names[j]} at {worst:.1f} "
                                    f"{'rad' if key == 'p_range' else 'rad/s'} ({name}), beyond its protocol "
                                    f"range [{lo:g}, {hi:g}] (motor_types.{self._motor_types[j]}.{key})")

    def _request_stop(self, args):
        """Safe stop: decelerate along a jerk-limited stop, then HOLD (the loop disables afterwards)."""
        self.shutting_down = bool(args.get("shutdown", False))
        if self.mode in (MOVING, TRACKING):
            self._abort_goal(args.get("reason", "stopped"))
            self.mode_machine.apply("stop")
            self.run = None
            self.track_start_s = None
            self._start_move(self.moves.plan_stop(self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref))
        return {"mode": self.mode.name}

    def client_gone(self, client: str) -> None:
        """The liveliness token of ``client`` vanished: stop its motion if the policy says so."""
        if (self.safety.client_liveliness == "hold" and self.goal is not None and self.goal.client == client
                and self.mode in (MOVING, TRACKING)):
            self._request_stop({"reason": f"client {client} is gone (safety.client_liveliness: hold)"})

    def _request_client_gone(self, args):
        """From the daemon's liveliness subscriber (not a zenoh query)."""
        self.client_gone(str(args.get("client")))
        return {"mode": self.mode.name}

    def fault(self, reason: str) -> None:
        if self.mode is not FAULT:
            self.fault_start_s = self.now_s
        self._abort_goal(f"fault: {reason}")
        self.mode_machine.apply("fault" if reason != "estop" else "estop", reason)
        self.hold_regulator = None
        self.move = None
        self.run = None
        self.track_start_s = None

    # ------------------------------------------------------------------ helpers
    def _new_goal(self, kind, target, state, client, name=None, received_s=None) -> Goal:
        self._goal_ids += 1
        self._last_goal_s = self.now_s
        return Goal(self._goal_ids, kind, [float(v) for v in target], state, client, name, received_s, self._wall())

    def _abort_goal(self, reason: str) -> None:
        g = self.goal
        if g is not None and g.state in GOAL_UNDER_WAY:
            g.state, g.reason = GoalState.ABORTED, reason
            self.mode_machine.note("goal_aborted", f"goal {g.id} ({g.kind}): {reason}")

    def _wall(self) -> float:
        return self.now_s if self.wall_s is None else self.wall_s

    def _hold_here(self) -> None:
        self.hold_regulator = None
        self.hold_angle[:] = self.theta
        self.theta_ref[:] = self.theta
        self.theta_dot_ref[:] = 0.0
        self.theta_ddot_ref[:] = 0.0

    def _hold_at(self, angle) -> None:
        self.hold_angle[:] = angle
        self.theta_ref[:] = angle
        self.theta_dot_ref[:] = 0.0
        self.theta_ddot_ref[:] = 0.0

    def _start_move(self, move: Move) -> None:
        self.hold_regulator = None
        self.move = move
        self.move_start_s = self.now_s

    # ------------------------------------------------------------------ the tick
    def step(self, inp: TickRecord, out: TickRecord) -> None:
        """One tick without requests in between: :meth:`estimate` from ``inp``, then :meth:`control` into
        ``out``."""
        self.estimate(inp)
        self.control(out)

    def estimate(self, inp: TickRecord) -> None:
        """The tick's measured state of ``inp`` in: the joint state and the prediction at the command's
        time. The loop answers its queued requests and latches the faults it found after this (they see
        this tick's state) and before :meth:`control` (they act from this tick on)."""
        flags = int(inp.flags[0])
        self.now_s = float(inp.time_s[0])
        stamp_ns = int(inp.stamp_ns[0])
        self.wall_s = stamp_ns * 1e-9 if stamp_ns else None
        self.mu, self.mu_dot, self.zeta_measured = inp.motor_angle, inp.motor_velocity, inp.motor_torque
        self.theta_true = inp.joint_angle_true
        self.truth_valid = bool(flags & FLAG_TRUTH)
        self.state_fresh = not flags & FLAG_REPLY_MISSING
        self.estimator.update(self.mu, self.mu_dot, self.zeta_measured, self.theta, self.theta_dot)
        np.multiply(self.theta_dot, self.lookahead_s, out=self.theta_pred)
        self.theta_pred += self.theta

    def control(self, out: TickRecord) -> None:
        """The mode's law on the estimated state: the command (to act at the tick's time + lookahead) and
        the rest of the controller's outputs into ``out``."""
        self._control()
        np.copyto(out.outputs, self._out)
        mode = self.mode_machine.mode
        out.mode[0] = mode
        out.goal_id[0] = self.goal.id & 0xFFFF if self.goal is not None else 0
        out.flags[0] = ((int(out.flags[0]) & ~CONTROLLER_FLAGS) | (FLAG_LIMIT_ACTIVE if self.limit_active else 0)
                        | (FLAG_FAULT if self.mode_machine.faults else 0) | (FLAG_ENABLE if self.motors_on else 0))

    def _control(self) -> None:
        """The mode's law -> tau_des -> torque filter -> the MIT command (built here, nowhere else)."""
        t_act = self.now_s + self.lookahead_s
        mode = self.mode
        tau = self.tau_des
        if mode is HOLD:
            if self.hold_regulator is not None:
                self.hold_regulator.hold(tau)
            else:
                self.dynamics.gravity(self.theta_pred, tau)
                self.pd.add(self.hold_angle, self.theta_dot_ref, self.theta_pred, self.theta_dot, tau)
            self._settle_check()
        elif mode is MOVING or (mode is TRACKING and self.track_start_s is None):
            self._step_move(t_act, tau)
        elif mode is TRACKING:
            self._step_track(t_act, tau)
        elif mode is FAULT and self.motors_on:
            self._fault_damping(tau)
        else:                                        # DISABLED, or FAULT after damping: motors off
            tau[:] = 0.0
            self._command_off()
            return
        if self.mode is FAULT and mode is not FAULT:   # a path fault in this tick: damp from now
            self._fault_damping(tau)
        self.limit_active = self.filter.apply(tau, self.zeta_cmd)
        # the MIT command: kd about v_des = S theta_dot_ref, t_ff = zeta, and (control.motor_stiffness_Nm_rad)
        # kp about p_des = the motor angle predicted at the command's time, mu + mu_dot * lookahead: about
        # nothing while the loop runs (it acts on the deviation within a period), a hold where the arm was
        # going if the loop dies and the firmware keeps its last command
        if self.mode is FAULT:                  # damping only: the motors' kd about standstill
            self.motor_velocity_ref[:] = 0.0
            self.motor_kp[:] = 0.0
        else:
            np.dot(self._S, self.theta_dot_ref, out=self.motor_velocity_ref)
            if self._holds:
                np.multiply(self.mu_dot, self.lookahead_s, out=self.motor_angle_cmd)
                self.motor_angle_cmd += self.mu
                self.motor_kp[:] = self.motor_stiffness
        self.motor_kd[:] = self.motor_damping
        run = self.run
        if run is not None and self.track_start_s is not None:
            run.qp_active_ticks += self.limit_active
            peak = float(np.abs(self.zeta_cmd).max())
            if peak > run.max_motor_torque_Nm:
                run.max_motor_torque_Nm = peak

    def _command_off(self) -> None:
        self.zeta_cmd[:] = 0.0
        self.motor_kp[:] = 0.0
        self.motor_kd[:] = 0.0
        self.motor_velocity_ref[:] = 0.0
        self.limit_active = False

    def _fault_damping(self, tau) -> None:
        """FAULT: tau = -D theta_dot while every motor's reply is fresh. With one missing, theta_dot is
        stale (a silent motor's last velocity would be damped for ever and drive the arm): tau = 0, and
        the motors' own kd about standstill (MIT, from their encoders) damps alone."""
        if self.state_fresh:
            np.multiply(self.damping, self.theta_dot, out=tau)
            tau *= -1.0
        else:
            tau[:] = 0.0

    def _step_move(self, t_act, tau) -> None:
        move = self.move
        over = move.sample_into(t_act - self.move_start_s, self._reference_rows)   # theta_ref, _dot, _ddot
        g = self.goal
        if g is not None and g.first_motion_s is None:
            g.first_motion_s = self._wall()   # this tick's command carries it: out at the tick's end (its compute later)
        if over and self.mode is TRACKING:      # at the trajectory's start state: track from its end
            self.track_start_s = self.move_start_s + move.duration_s
            self.move = None
            if g is not None:
                g.state = GoalState.TRACKING
            self._step_track(t_act, tau)
            return
        self.dynamics.inverse_dynamics(self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref, tau)
        self.pd.add(self.theta_ref, self.theta_dot_ref, self.theta_pred, self.theta_dot, tau)
        if self._path_error_too_large(tau):
            return
        if over:
            self._hold_at(move.target_rad)
            self.move = None
            self.mode_machine.apply("finished")
            if g is not None and g.state is GoalState.MOVING:
                g.state = GoalState.SETTLING
                self._settle_until_s = self.now_s + self.safety.goal_settle_time_s

    def _step_track(self, t_act, tau) -> None:
        run = self.run
        tracker = run.tracker
        # the state measured now against the reference now (for the report) ...
        t_now = self.now_s - self.track_start_s
        if t_now >= -1e-9:
            k = tracker.interval(t_now)
            if k >= run.ticks:
                measured = self.theta
                if run.truth and self.truth_valid:
                    measured = self.theta_true
                else:
                    run.truth = False
                np.subtract(measured, tracker.reference(k)[:N], out=run.error[k])
                run.ticks = k + 1
        # ... and the command for when it acts
        over = tracker.torque(t_act - self.track_start_s, self.theta_pred, self.theta_dot, tau)
        if run.gravity and not over:
            self.dynamics.gravity(self.theta_pred, self._work)
            tau += self._work
        if over and getattr(tracker, "holds_goal", False):
            self.hold_regulator = tracker
        x_ref = tracker.reference(tracker.index)
        self.theta_ref[:] = x_ref[:N]
        self.theta_dot_ref[:] = x_ref[N:]
        if over and run.ticks > tracker.n_intervals:   # the final state is measured: report, hold
            self._finish_run(tau)
        elif over:                                      # the last command is out: hold the final pose
            self._hold_pose_torque(tracker.trajectory.joint_angle[-1], tau)
        else:
            self._path_error_too_large(tau)

    def _hold_pose_torque(self, angle, tau) -> None:
        if self.hold_regulator is not None:          # the run's goal, held by its belt-aware regulator
            self.hold_regulator.hold(tau)
            return
        self.dynamics.gravity(self.theta_pred, tau)
        self.pd.add(angle, self._zero, self.theta_pred, self.theta_dot, tau)

    def _finish_run(self, tau) -> None:
        run = self.run
        traj = run.tracker.trajectory
        e = run.error[:run.ticks]
        norms = np.linalg.norm(e, axis=1)
        report = {"rms_error_rad": float(np.sqrt(np.mean(norms ** 2))) if len(e) else float("nan"),
                  "final_error_rad": float(norms[-1]) if len(e) else float("nan"),
                  "max_error_rad": float(norms.max()) if len(e) else float("nan"),
                  "max_motor_torque_Nm": run.max_motor_torque_Nm,
                  "qp_active_ticks": run.qp_active_ticks,
                  "duration_s": traj.duration_s,
                  "truth": run.truth,
                  "ticks": run.ticks, **run.extra}
        estimates = getattr(run.tracker, "estimates", None)     # what a belt_lqr run's observer found out
        if estimates is not None:
            report["estimates"] = estimates()
        if self.goal is not None:
            self.goal.report = report
            self.goal.state = GoalState.DONE
            if self.goal.kind == "goto":             # a planned goto: reached as a goto is (HOLD settles it)
                self.goal.state = GoalState.SETTLING
                self._settle_until_s = self.now_s + self.safety.goal_settle_time_s
        self.run = None
        self.move = None
        self.track_start_s = None
        self.mode_machine.apply("finished")
        self._hold_at(traj.joint_angle[-1])
        self._hold_pose_torque(self.hold_angle, tau)     # this tick already holds the final pose

    def _path_error_too_large(self, tau) -> bool:
        """Path tolerance (``safety.path_tolerance_rad``): beyond it the goal is aborted and, by
        ``safety.path_tolerance_action``, the arm holds where it is (``tau`` becomes the hold torque) or
        faults (damping, then off). True when that happened."""
        np.subtract(self.theta_pred, self.theta_ref, out=self._work)
        np.abs(self._work, out=self._work)
        worst = self._work.max()
        if worst > self._path_tolerance_rad:
            i = int(self._work.argmax())
            reason = (f"path error: joint {i + 1} is {worst:.3f} rad from its reference "
                      f"(safety.path_tolerance_rad = {self.safety.path_tolerance_rad})")
            if self.safety.path_tolerance_action == "fault":
                self.fault(reason)
                return True
            self._abort_goal(reason)
            self.mode_machine.apply("finished")             # MOVING/TRACKING -> HOLD, here
            self.move = None
            self.run = None
            self.track_start_s = None
            self._hold_here()
            self._hold_pose_torque(self.hold_angle, tau)
            return True
        return False

    def _settle_check(self) -> None:
        g = self.goal
        if g is None or g.state is not GoalState.SETTLING:
            return
        np.subtract(self.theta, self.hold_angle, out=self._work)
        np.abs(self._work, out=self._work)
        if self._work.max() <= self._goal_tolerance_rad:
            g.state = GoalState.REACHED
        elif self.now_s > self._settle_until_s:
            g.state = GoalState.NOT_REACHED
            g.reason = (f"joint {int(self._work.argmax()) + 1} is {self._work.max():.4f} rad from the goal "
                        f"{self.safety.goal_settle_time_s} s after the move (safety.goal_tolerance_rad = "
                        f"{self.safety.goal_tolerance_rad})")

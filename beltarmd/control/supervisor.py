"""Goals: the requests that move the arm, their admission and their records.

:class:`GoalSupervisor` stands between the requests and the control law (:class:`~beltarmd.control.
controller.Controller`). On the loop's thread it answers the requests the loop takes from its queue
(``handle``), latches the faults the loop found (``fault``) and, after each tick's law, turns what the law
reports (``Controller.control``'s events: the first command of a move, tracking begun, a move or a run
over, a path error) into the goal's state and the run's report (``after_control``). It owns the goal
records (:class:`Goal`, immutable: a change is a new record), the goal ids, the goal rate limit and the
settle check. The law owns the mode, the motion and the state.

Every other thread (the daemon's request threads, ``status``, the recorder, the goal watch) reads
:attr:`GoalSupervisor.snapshot` (:class:`Snapshot`, immutable, replaced where anything in it changed):
the mode, the goal, the latched faults, where a planned goto would start. ``planned_goal_start``,
``cannot_run`` and ``prepare_run`` are the request side's pre-checks on it (the loop decides again).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import numpy as np

from ..bounds import printable
from ..errors import GoalError
from ..planning.library import Trajectory
from . import FEEDBACKS
from .controller import Controller
from .laws import (EVENT_FIRST_COMMAND, EVENT_MOVE_OVER, EVENT_PATH_ERROR, EVENT_RUN_OVER, EVENT_TRACKING,
                   RunReference)
from .goals import validate_joint_goal
from .operating_modes import Mode, transition
from .record import N_MOTORS
from .tracking import BeltStateFeedback, TrajectoryTracker

N = N_MOTORS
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


@dataclass(frozen=True)
class Goal:
    """The latest goto/run: what was asked and how it went (``state``: :class:`GoalState`). Immutable: the
    supervisor replaces the record where anything in it changes, so any thread reads a consistent one."""

    id: int
    kind: str                   # "goto" | "run"
    target: tuple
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
        """The record as a dict for a reply or a log (``report`` and ``plan`` are never changed once set)."""
        out = {name: getattr(self, name) for name in self.__dataclass_fields__}
        out["target"] = list(self.target)
        return out


@dataclass(frozen=True)
class Snapshot:
    """What other threads may read of the supervisor and the law, as of the tick that last changed it."""

    mode: Mode
    goal: Goal | None
    faults: tuple[str, ...]
    faults_dropped: int
    planned_start: tuple[float, ...]    # where a planned goto starts: the held pose or the move's target
    last_goal_s: float                  # controller time of the latest accepted goal
    shutting_down: bool


def _deadman(args) -> str | None:
    """The client whose disappearance stops the goal: only one that asked (``"deadman": true``); a
    fire-and-forget goal (no flag) completes and holds whoever sent it."""
    return str(args["client"]) if args.get("deadman") and args.get("client") else None


class GoalSupervisor:
    def __init__(self, law: Controller):
        self.law = law
        self.goal_id = 0                 # the latest goal's id (16 bits) after the last tick: the state message's
        self.arm = law.arm
        cfg = law.arm.config
        self.safety = cfg.safety
        self._goal_period_s = 1.0 / self.safety.goal_rate_limit_hz
        self._settle_time_s = self.safety.goal_settle_time_s
        self._goal_tolerance_rad = self.safety.goal_tolerance_rad
        self._motor_names = [m.name for m in cfg.motors]
        self._motor_types = [m.type for m in cfg.motors]
        self._motor_ranges = [cfg.motor_types[t] for t in self._motor_types]
        self._work = np.zeros(N)
        self.goal: Goal | None = None
        self._goal_ids = 0
        self._last_goal_s = -math.inf
        self._settle_until_s = 0.0
        self.shutting_down = False
        self.snapshot: Snapshot
        self._publish()

    # ------------------------------------------------------------------ the loop's thread
    def handle(self, name: str, args: dict) -> dict:
        """Answer one request: a reply dict with ``ok`` and either the outcome or ``reason``."""
        method = getattr(self, f"_request_{name}", None)
        if method is None:
            return {"ok": False, "reason": f"unknown request {name!r}"}
        try:
            return {"ok": True, **method(args or {})}
        except GoalError as exc:
            return {"ok": False, "reason": str(exc)}
        finally:
            self._publish()

    def fault(self, reason: str) -> None:
        """A fault the loop found (or an estop): the goal aborted, the law to FAULT."""
        self._abort_goal(f"fault: {reason}")
        self.law.fault(reason)
        self._publish()

    def client_gone(self, client: str) -> None:
        """The liveliness token of ``client`` vanished: stop its motion if the policy says so."""
        g = self.goal
        if (self.safety.client_liveliness == "hold" and g is not None and g.client == client
                and self.law.mode in (MOVING, TRACKING)):
            self._request_stop({"reason": f"client {client} is gone (safety.client_liveliness: hold)"})
            self._publish()

    def after_control(self, events: int) -> None:
        """The tick's law reported ``events`` (its Command's ``events``): the goal follows; :attr:`goal_id`
        (what the state message carries) is the latest goal's then."""
        g = self.goal
        if events:
            if g is not None:
                self._follow(events)
            else:
                self._publish()
        elif g is not None and g.state is GoalState.SETTLING and self.law.mode is HOLD:
            self._settle_check(g)
        g = self.goal
        self.goal_id = 0 if g is None else g.id & 0xFFFF

    # ------------------------------------------------------------------ any thread: pre-checks on the snapshot
    def planned_goal_start(self) -> np.ndarray:
        """Where a planned goto starts, at rest: the held pose, or the target of the move under way (the
        approach finishes it); GoalError when a goto would be refused now. Read by a request thread
        before planning (the run request checks again when the plan arrives)."""
        snap = self.snapshot
        transition(snap.mode, "goto")
        self._admit(snap)
        return np.array(snap.planned_start)

    def cannot_run(self, feedback) -> str | None:
        """Why a run would be refused whatever its trajectory (wrong mode, goal rate, feedback), or None.
        A cheap pre-check for other threads (loading a trajectory and its feed-forward correction take
        milliseconds); the run request decides."""
        snap = self.snapshot
        try:
            transition(snap.mode, "run")
            self._admit(snap)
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
        law = self.law
        trajectory: Trajectory = args["trajectory"]  # loaded and checked by the caller (file I/O is not for this thread)
        validate_joint_goal(trajectory.joint_angle[0], law.lower, law.upper, "trajectory start")
        out_of_limits = (trajectory.joint_angle < law.lower) | (trajectory.joint_angle > law.upper)
        if out_of_limits.any():
            k, i = np.argwhere(out_of_limits)[0]
            raise GoalError(f"trajectory leaves joint {i + 1}'s limits at t = {trajectory.time[k]:.3f} s "
                            f"({trajectory.joint_angle[k, i]:.4f} rad)")
        self._check_motor_ranges(trajectory)
        if abs(trajectory.dt - law.dt_s) > 1e-9:
            raise GoalError(f"trajectory step {trajectory.dt * 1e3:g} ms differs from the loop period "
                            f"{law.dt_s * 1e3:g} ms")
        feedback = args.get("feedback") or law.tracking_feedback
        feedforward = bool(args.get("feedforward", law.tracking_feedforward))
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
        else:
            gain = None if feedback == "ilqr" else (np.hstack([np.diag(law.pd.kp), np.diag(law.pd.kd)])
                                                    if feedback == "pd" else np.zeros((N, 2 * N)))
            tracker = TrajectoryTracker(trajectory, self.arm.transmission,
                                        use_feedforward=feedforward, feedback_gain=gain,
                                        correction=args.get("correction"))
        progress = RunReference(tracker, np.zeros((trajectory.n_intervals + 1, N)),
                               gravity=feedback == "pd" and not feedforward)
        progress.extra = {"feedforward": feedforward, "feedback": feedback,
                          "feedforward_correction": feedforward and args.get("correction") is not None}
        if note:
            progress.extra["feedback_note"] = note
        return {**args, "prepared_run": (progress, note)}

    # ------------------------------------------------------------------ requests
    def _request_enable(self, args):
        self.law.enable()
        return {"mode": self.law.mode.name}

    def _request_disable(self, args):
        self._abort_goal("disabled")
        self.law.disable()
        return {"mode": self.law.mode.name}

    def _request_estop(self, args):
        self.fault(printable(args.get("reason") or "estop"))
        return {"mode": self.law.mode.name}

    def _request_reset(self, args):
        self.law.reset()
        return {"mode": self.law.mode.name}

    def _request_goto(self, args):
        law = self.law
        law.mode_machine.allowed("goto")                  # wrong state: refused before anything else
        self._admit(None)
        target = validate_joint_goal(args.get("joint_angle"), law.lower, law.upper)
        move = law.moves.plan(law.theta_ref, law.theta_dot_ref, law.theta_ddot_ref, target,
                              minimum_duration_s=args.get("duration_s"))
        # accepted: from here on nothing can fail
        self._abort_goal("replaced by a new goal")
        law.start_goto(move)
        self._new_goal("goto", target, GoalState.MOVING, args, plan=args.get("plan"))
        return {"goal_id": self.goal.id, "duration_s": move.duration_s}

    def _request_run(self, args):
        law = self.law
        law.mode_machine.allowed("run")
        self._admit(None)
        if "prepared_run" not in args:
            args = self.prepare_run(args)
        progress, note = args["prepared_run"]
        trajectory = progress.tracker.trajectory
        approach = law.moves.plan(law.theta_ref, law.theta_dot_ref, law.theta_ddot_ref,
                                  np.asarray(trajectory.joint_angle[0], float), trajectory.joint_velocity[0],
                                  what="approach to the trajectory start")
        self._abort_goal("replaced by a new goal")
        law.start_run(progress, approach)
        # a planned goto is tracked as a run (beltarmd.daemon.planner): its kind and plan say so
        self._new_goal(args.get("kind", "run"), trajectory.joint_angle[-1], GoalState.APPROACHING, args,
                       name=args.get("name"), plan=args.get("plan"))
        reply = {"goal_id": self.goal.id, "approach_s": approach.duration_s, "duration_s": trajectory.duration_s}
        if note:
            reply["feedback_note"] = note
        return reply

    def _request_stop(self, args):
        """Safe stop: decelerate along a jerk-limited stop, then HOLD (the loop disables afterwards)."""
        self.shutting_down = bool(args.get("shutdown", False))
        if self.law.mode in (MOVING, TRACKING):
            self._abort_goal(args.get("reason", "stopped"))
            self.law.stop()
        return {"mode": self.law.mode.name}

    def _request_client_gone(self, args):
        """From the daemon's liveliness subscriber (not a zenoh query)."""
        self.client_gone(str(args.get("client")))
        return {"mode": self.law.mode.name}

    # ------------------------------------------------------------------ goals
    def _admit(self, snap: Snapshot | None) -> None:
        """A goal now: not while stopping, not faster than ``safety.goal_rate_limit_hz``."""
        shutting_down, last_goal_s = ((self.shutting_down, self._last_goal_s) if snap is None
                                      else (snap.shutting_down, snap.last_goal_s))
        if shutting_down:
            raise GoalError("the daemon is stopping")
        if self.law.now_s - last_goal_s < self._goal_period_s:
            raise GoalError(f"too many goals: at most {self.safety.goal_rate_limit_hz:g} per second "
                            f"(safety.goal_rate_limit_hz)")

    def _new_goal(self, kind, target, state, args, name=None, plan=None) -> None:
        self._goal_ids += 1
        self._last_goal_s = self.law.now_s
        self.goal = Goal(self._goal_ids, kind, tuple(float(v) for v in target), state, _deadman(args), name,
                         args.get("received_s"), self.law.wall_time_s(), plan=plan)

    def _abort_goal(self, reason: str) -> None:
        g = self.goal
        if g is not None and g.state in GOAL_UNDER_WAY:
            self.goal = replace(g, state=GoalState.ABORTED, reason=reason)
            self.law.mode_machine.note("goal_aborted", f"goal {g.id} ({g.kind}): {reason}")

    def _follow(self, events: int) -> None:
        """The goal after the law's ``events`` of this tick (a bit each, in the order they happen)."""
        law, g = self.law, self.goal
        if events & EVENT_FIRST_COMMAND and g.first_motion_s is None:
            g = replace(g, first_motion_s=law.wall_time_s())   # this tick's command carries it
        if events & EVENT_TRACKING and g.state in GOAL_UNDER_WAY:
            g = replace(g, state=GoalState.TRACKING)
        if events & EVENT_RUN_OVER and g.state in GOAL_UNDER_WAY:
            report = self._report(law.finished_run)
            if g.kind == "goto":             # a planned goto: reached as a goto is (HOLD settles it)
                g = replace(g, report=report, state=GoalState.SETTLING)
                self._settle_until_s = law.now_s + self._settle_time_s
            else:
                g = replace(g, report=report, state=GoalState.DONE)
        if events & EVENT_MOVE_OVER and g.state is GoalState.MOVING:
            g = replace(g, state=GoalState.SETTLING)
            self._settle_until_s = law.now_s + self._settle_time_s
        self.goal = g
        if events & EVENT_PATH_ERROR:
            self._abort_goal(law.path_error if law.mode is not FAULT else f"fault: {law.path_error}")
        self._publish()

    def _report(self, run: RunReference) -> dict:
        """A run's figures, tracked to its end."""
        e = run.error[:run.ticks]
        norms = np.linalg.norm(e, axis=1)
        report = {"rms_error_rad": float(np.sqrt(np.mean(norms ** 2))) if len(e) else float("nan"),
                  "final_error_rad": float(norms[-1]) if len(e) else float("nan"),
                  "max_error_rad": float(norms.max()) if len(e) else float("nan"),
                  "max_motor_torque_Nm": run.max_motor_torque_Nm,
                  "qp_active_ticks": run.qp_active_ticks,
                  "duration_s": run.tracker.trajectory.duration_s,
                  "truth": run.truth,
                  "ticks": run.ticks, **run.extra}
        estimates = getattr(run.tracker, "estimates", None)     # what a belt_lqr run's observer found out
        if estimates is not None:
            report["estimates"] = estimates()
        return report

    def _settle_check(self, g: Goal) -> None:
        law = self.law
        np.subtract(law.theta, law.hold_angle, out=self._work)
        np.abs(self._work, out=self._work)
        if self._work.max() <= self._goal_tolerance_rad:
            self.goal = replace(g, state=GoalState.REACHED)
        elif law.now_s > self._settle_until_s:
            self.goal = replace(g, state=GoalState.NOT_REACHED, reason=(
                f"joint {int(self._work.argmax()) + 1} is {self._work.max():.4f} rad from the goal "
                f"{self.safety.goal_settle_time_s} s after the move (safety.goal_tolerance_rad = "
                f"{self.safety.goal_tolerance_rad})"))
        else:
            return
        self._publish()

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

    def _publish(self) -> None:
        law = self.law
        mm = law.mode_machine
        move = law.move
        start = move.target_rad if law.mode is MOVING and move is not None else law.hold_angle
        self.snapshot = Snapshot(law.mode, self.goal, tuple(mm.faults), mm.faults_dropped,
                                 tuple(float(v) for v in start), self._last_goal_s, self.shutting_down)

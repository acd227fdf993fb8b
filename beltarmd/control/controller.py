"""The control law: one tick without any I/O, joint state -> mode logic -> law -> torque filter -> zeta.

:class:`Controller` is what the daemon's loop calls once per tick, from the loop's own thread, with
single-writer records in and out (:mod:`beltarmd.control.record`). Per tick
``estimate(motors, timing, truth)`` reads the loop's corrected motor state (:class:`MotorState`) and the
tick's time (:class:`Timing`) and writes the law's own :class:`Estimate` (theta, theta_dot, theta
predicted where the command acts), which it returns; ``truth`` is the lock-step rig's input for run
reports (the simulator's true joint angles, or None; it is in no record). The loop then hands the tick's
requests and faults to the goal supervisor (:mod:`beltarmd.control.supervisor`), which drives the law
through its transitions (``enable``, ``disable``, ``reset``, ``fault``, ``start_goto``, ``start_run``,
``stop``); ``control(estimate)`` computes the mode's law on that estimate and writes everything it decides
into the law's own :class:`Command` (reference, desired joint torques, the full MIT command of every motor,
mode, the law's flags), which it returns; the tick's events (``EVENT_*`` bits: a move's first command,
tracking begun, a move or a run over, a path error) are in :attr:`Controller.events` for the supervisor.
Nothing else goes in or out per tick. The law keeps its own state between ticks (mode machine, move, run,
reference) in private preallocated arrays laid out like the Command's rows, which it hands over with one
block copy at the end of ``control``. It knows nothing of goals.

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

from dataclasses import dataclass, field

import numpy as np

from ..errors import GoalError
from ..model.arm import Arm
from .filter import TorqueFilter
from .goals import Move, JerkLimitedMoves
from .operating_modes import Mode, ModeMachine
from .record import (COMMAND_ROWS, FLAG_ENABLE, FLAG_FAULT, FLAG_LIMIT_ACTIVE, FLAG_REPLY_MISSING, N_MOTORS,
                     Command, Estimate, MotorState, Timing)
from .tracking import GravityCompensation, JointPD, JointStateEstimator, TrajectoryTracker

N = N_MOTORS
# the modes as module constants: on Python 3.11 an enum member's attribute lookup (HOLD) costs
# microseconds, several times per tick
DISABLED, HOLD, MOVING, TRACKING, FAULT = Mode.DISABLED, Mode.HOLD, Mode.MOVING, Mode.TRACKING, Mode.FAULT


# what a tick's law reports to the goal supervisor (bits of ``control``'s return value)
EVENT_FIRST_COMMAND = 1     # the first command of a move (goto, approach or stop) goes out this tick
EVENT_TRACKING = 2          # the approach is over: the trajectory is tracked from this tick
EVENT_MOVE_OVER = 4         # a goto's move reached its end: HOLD at its target
EVENT_RUN_OVER = 8          # a run tracked to its end and its final state measured (``finished_run``)
EVENT_PATH_ERROR = 16       # beyond safety.path_tolerance_rad: HOLD or FAULT (``path_error`` says why)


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
        self.dynamics = GravityCompensation(arm.model)
        self.pd = JointPD(control.hold_kp_Nm_rad, control.hold_kd_Nms_rad)
        self.damping = np.asarray(control.damping_kd_Nms_rad, dtype=float)
        self.damping_time_s = control.damping_time_s
        self.filter = TorqueFilter(arm.transmission.S, arm.torque_limits_Nm, control.filter_joint_weight,
                                   control.filter_regularization, control.torque_rate_limit_Nm_s, self.dt_s)
        # the estimator's output: the law's Estimate (its views are the joint state the law computes on)
        self.estimated = Estimate()
        self.theta, self.theta_dot, self.theta_pred = self.estimated.all_rows
        # the law's own state, as its Command's rows (handed over with one block copy at the end of control)
        self.command = Command()
        self._out = np.zeros((len(COMMAND_ROWS), N))
        (self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref,
         self.tau_des, self.motor_angle_cmd, self.motor_velocity_ref, self.motor_kp, self.motor_kd,
         self.zeta_cmd) = self._out               # views (the MIT command: p_des, v_des, kp, kd, t_ff)
        self._reference_rows = self._out[0:3]       # theta_ref, theta_dot_ref, theta_ddot_ref: ruckig's output
        assert COMMAND_ROWS[0:3] == ("reference_joint_angle", "reference_joint_velocity", "reference_joint_acceleration")
        # read per tick: attributes, not dict look-ups
        self._path_tolerance_rad = safety.path_tolerance_rad
        self._path_faults = safety.path_tolerance_action == "fault"
        # the tick's input (views into the MotorState given to estimate; valid until the next estimate)
        self.mu, self.mu_dot, self.zeta_measured = (np.zeros(N) for _ in range(3))
        self.theta_true = None                      # the lock-step rig's truth of this tick (None: none)
        self.state_fresh = True                     # every motor replied this tick
        self.hold_angle = np.zeros(N)
        self.hold_regulator = None                  # a finished belt_lqr run holds its goal with its own regulator
        self.limit_active = False
        self._work = np.zeros(N)
        self._zero = np.zeros(N)
        # what is going on
        self.move: Move | None = None
        self.move_start_s = 0.0
        self._first_command = False                 # the move's first command is still to go out
        self.run: RunProgress | None = None
        self.track_start_s: float | None = None
        self.fault_start_s = 0.0
        self.finished_run: RunProgress | None = None   # the run of the latest EVENT_RUN_OVER
        self.path_error = ""                        # why the latest EVENT_PATH_ERROR
        self.events = 0                             # the latest control's EVENT_* bits (the supervisor's input)
        self.now_s = 0.0                             # controller time (s): one period per tick
        self.wall_s = None                           # CLOCK_MONOTONIC of the tick's deadline (s), from the loop

    @property
    def mode(self) -> Mode:
        return self.mode_machine.mode

    @property
    def motors_on(self) -> bool:
        """Whether the motors should be enabled (FAULT keeps them on while it damps)."""
        if self.mode is FAULT:
            return self.now_s - self.fault_start_s < self.damping_time_s
        return self.mode_machine.motors_enabled

    def wall_time_s(self) -> float:
        """CLOCK_MONOTONIC (s) of this tick's deadline (the controller's time where the loop gave none)."""
        return self.now_s if self.wall_s is None else self.wall_s

    # ------------------------------------------------------------------ transitions (the supervisor's, loop thread)
    def enable(self) -> None:
        was = self.mode
        self.mode_machine.apply("enable")
        if was is DISABLED:
            self._hold_here()
            self.filter.reset(self.zeta_measured)
            self.estimator.reset()

    def disable(self) -> None:
        self.mode_machine.apply("disable")
        self._end_motion()

    def reset(self) -> None:
        if self.mode is FAULT and self.motors_on:
            raise GoalError("still damping after the fault: reset again in a moment")
        self.mode_machine.apply("reset")

    def fault(self, reason: str) -> None:
        if self.mode is not FAULT:
            self.fault_start_s = self.now_s
        self.mode_machine.apply("fault" if reason != "estop" else "estop", reason)
        self._end_motion()

    def start_goto(self, move: Move) -> None:
        """MOVING along ``move`` (planned from the reference now), HOLD at its end."""
        self.mode_machine.apply("goto")
        self._start_move(move)

    def start_run(self, run: RunProgress, approach: Move) -> None:
        """TRACKING: along ``approach`` to the trajectory's start state, then the trajectory."""
        self.mode_machine.apply("run")
        self._start_move(approach)
        self.run = run
        self.track_start_s = None

    def stop(self) -> None:
        """A move or a run: decelerate along a jerk-limited stop, then HOLD."""
        if self.mode in (MOVING, TRACKING):
            self.mode_machine.apply("stop")
            self.run = None
            self.track_start_s = None
            self._start_move(self.moves.plan_stop(self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref))

    # ------------------------------------------------------------------ helpers
    def _end_motion(self) -> None:
        self.hold_regulator = None
        self.move = None
        self.run = None
        self.track_start_s = None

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
        self._first_command = True

    # ------------------------------------------------------------------ the tick
    def estimate(self, motors: MotorState, timing: Timing, truth=None) -> Estimate:
        """The tick's state in: the joint state and the prediction at the command's time, from the loop's
        corrected motor state ``motors`` at ``timing``'s time, into the law's :class:`Estimate` (returned).
        ``truth``: the simulator's true joint angles of this tick (rad, (4,)) where a lock-step rig reads
        them, for run reports; None otherwise. The loop hands the supervisor its queued requests and the
        faults it found after this (they see this tick's state) and before :meth:`control` (they act from
        this tick on)."""
        self.now_s = float(timing.time_s[0])
        stamp_ns = int(timing.stamp_ns[0])
        self.wall_s = stamp_ns * 1e-9 if stamp_ns else None
        self.mu, self.mu_dot, self.zeta_measured = motors.motor_angle, motors.motor_velocity, motors.motor_torque
        self.theta_true = truth
        self.state_fresh = not motors.flags[0] & FLAG_REPLY_MISSING
        self.estimator.update(self.mu, self.mu_dot, self.zeta_measured, self.theta, self.theta_dot)
        np.multiply(self.theta_dot, self.lookahead_s, out=self.theta_pred)
        self.theta_pred += self.theta
        return self.estimated

    def control(self, estimate: Estimate | None = None) -> Command:
        """The mode's law on ``estimate`` (the law's own by default; another is copied in first): the command
        (to act at the tick's time + lookahead) and the rest of the law's outputs into its :class:`Command`
        (returned). The tick's events: :attr:`events` (``EVENT_*`` bits, 0 on most ticks)."""
        if estimate is not None and estimate is not self.estimated:
            np.copyto(self.estimated.all_rows, estimate.all_rows)
        self.events = 0
        self._control()
        command = self.command
        np.copyto(command.all_rows, self._out)
        command.mode[0] = self.mode_machine.mode
        command.flags[0] = ((FLAG_LIMIT_ACTIVE if self.limit_active else 0)
                            | (FLAG_FAULT if self.mode_machine.faults else 0) | (FLAG_ENABLE if self.motors_on else 0))
        return command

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
        if self._first_command:               # this tick's command carries it: out at the tick's end
            self._first_command = False
            self.events |= EVENT_FIRST_COMMAND
        if over and self.mode is TRACKING:      # at the trajectory's start state: track from its end
            self.track_start_s = self.move_start_s + move.duration_s
            self.move = None
            self.events |= EVENT_TRACKING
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
            self.events |= EVENT_MOVE_OVER

    def _step_track(self, t_act, tau) -> None:
        run = self.run
        tracker = run.tracker
        # the state measured now against the reference now (for the report) ...
        t_now = self.now_s - self.track_start_s
        if t_now >= -1e-9:
            k = tracker.interval(t_now)
            if k >= run.ticks:
                measured = self.theta
                if run.truth and self.theta_true is not None:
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
        self.finished_run = run                      # its report: the supervisor's
        self.events |= EVENT_RUN_OVER
        self.run = None
        self.move = None
        self.track_start_s = None
        self.mode_machine.apply("finished")
        self._hold_at(traj.joint_angle[-1])
        self._hold_pose_torque(self.hold_angle, tau)     # this tick already holds the final pose

    def _path_error_too_large(self, tau) -> bool:
        """Path tolerance (``safety.path_tolerance_rad``): beyond it, by ``safety.path_tolerance_action``,
        the arm holds where it is (``tau`` becomes the hold torque) or faults (damping, then off), and the
        tick reports EVENT_PATH_ERROR (the supervisor aborts the goal). True when that happened."""
        np.subtract(self.theta_pred, self.theta_ref, out=self._work)
        np.abs(self._work, out=self._work)
        worst = self._work.max()
        if worst > self._path_tolerance_rad:
            i = int(self._work.argmax())
            self.path_error = (f"path error: joint {i + 1} is {worst:.3f} rad from its reference "
                               f"(safety.path_tolerance_rad = {self._path_tolerance_rad})")
            self.events |= EVENT_PATH_ERROR
            if self._path_faults:
                self.fault(self.path_error)
                return True
            self.mode_machine.apply("finished")             # MOVING/TRACKING -> HOLD, here
            self._end_motion()
            self._hold_here()
            self._hold_pose_torque(self.hold_angle, tau)
            return True
        return False
